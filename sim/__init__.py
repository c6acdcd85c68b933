"""The robot (description, kinematics, dynamics) and the world (scenes, scenarios, physics core)."""
