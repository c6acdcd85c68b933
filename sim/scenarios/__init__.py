"""Scenario data files (TOML): linear, spray, inspection. See sim/scenario.py for the format."""
