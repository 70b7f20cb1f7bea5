"""flycrane-sitl bench: the figures are printed, never asserted in tests."""
