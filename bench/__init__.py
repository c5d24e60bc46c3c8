"""Benchmarks: each script prints a readable table and a JSON line."""
