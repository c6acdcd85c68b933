"""The IRM service: `irmpc service irm [--backend learned|grid]` (the entry that services/commands/service.py
names); the service itself is services/irm/service.py, its pure core services/irm/core.py."""

from services.irm.service import add_arguments, main

__all__ = ["add_arguments", "main"]
