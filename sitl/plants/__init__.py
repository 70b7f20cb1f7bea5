"""Simulated teams (MuJoCo world, lockstep, kinematic, low-level control); no onboard IO."""
