"""The arm service's entry for `irmpc service arm` (the registry names services.arm_service).

The service itself lives in services/arm/service.py, its pure core in services/arm/controller.py.
"""

from services.arm.service import SERVICE, ArmService, add_arguments, main

__all__ = ["SERVICE", "ArmService", "add_arguments", "main"]
