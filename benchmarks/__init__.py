"""Benchmarks: one command each, tables side by side with reference libraries, results to JSON."""
