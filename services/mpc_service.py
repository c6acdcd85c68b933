"""The MPC service: `irmpc service mpc [flags]` (the entry that services/commands/service.py names); the
service itself is services/mpc/service.py, its pure core services/mpc/core.py."""

from services.mpc.service import add_arguments, main

__all__ = ["add_arguments", "main"]
