"""Tooling: MCAP logs, replay and record, simulated logs, process helpers, the benchmark."""
