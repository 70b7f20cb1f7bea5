"""The team bus: Zenoh, its in-process twin and impairments, on shared machinery."""
