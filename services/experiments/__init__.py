"""The paper's experiments: run a scenario with a planner (every service a process), metrics, comparison."""
