"""Drivers that exercise a running service from outside: latency benchmark and fuzzing."""
