"""Benchmarks on simulated drives; never imported by the daemon."""
