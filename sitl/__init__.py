"""The simulator: MuJoCo plants, fake PX4s, MoCap, the testbed; imports onboard, groundstation."""
