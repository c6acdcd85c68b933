"""Benchmarks behind `irmpc bench NAME --json`; one module each, see services/commands/bench.py."""
