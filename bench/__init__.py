"""Benchmarks: each module's run() returns (metric, target, measured) rows; run_all prints one table."""
