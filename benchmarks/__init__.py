"""Benchmarks: env and agent speed, and the ncpa-bench command comparing controllers."""
