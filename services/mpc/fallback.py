"""The in-process fallback IRM of the MPC: the grid backend of a map file, as the core's `IrmSource`.

Not part of the core because it reads a file (at `load()`, before the service announces itself ready);
the core only calls it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from irm_model.grid import GridBackend
from services.planning.irm_guide import BackendIrm, IrmGuide
from sim.robot import Robot


class FallbackGrid:
    """The in-process fallback IRM: the grid backend of a map file, as the core's `IrmSource`.

    `load()` reads the map (torch and the map take seconds); a map that does not load leaves `error` set,
    and every call then raises, so the core's chain goes on to hold and names it.
    """

    def __init__(self, path: Path, irm_config: object, robot: Robot | None = None) -> None:
        """`robot`: the robot the map must be of (default: the Panda on the Scout)."""
        self.path = Path(path)
        self.robot = robot
        self.irm_config = irm_config
        self.error = ""
        self._irm: BackendIrm | None = None

    def load(self) -> bool:
        try:
            self._irm = BackendIrm.from_config(GridBackend.from_file(self.path, self.robot), self.irm_config)
            self.error = ""
            return True
        except Exception as exc:  # noqa: BLE001 - any failure: no fallback map, the chain ends at hold
            self.error = f"{type(exc).__name__}: {exc}"
            return False

    @property
    def loaded(self) -> bool:
        return self._irm is not None

    def __call__(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray, stamp_ns: int, dt_ns: int
    ) -> IrmGuide:
        if self._irm is None:
            raise RuntimeError(f"fallback map {self.path} not loaded: {self.error or 'not tried'}")
        return self._irm(T_world_ee, base_xy_yaw, stamp_ns, dt_ns)
