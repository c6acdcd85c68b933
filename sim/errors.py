"""Root exception of the sim package."""


class SimError(Exception):
    """Any error raised by irmpc's robot model, kinematics or simulation."""
