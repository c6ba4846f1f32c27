"""Simulation: photographic floors, chassis-like drives, an independent renderer. Not needed on the robot."""
