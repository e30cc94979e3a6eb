"""Benchmarks of hcci-mpc: timing lives here, never in unit tests."""
