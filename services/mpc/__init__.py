"""The MPC: IRM-guided base motion, one ProxSuite QP per tick (real-time iteration).

* `config`: `MpcConfig`, the tuning file (deploy/mpc.toml).
* `obstacles`: the obstacle map as signed distances of the base footprint's covering circles.
* `costs`: the MPC's QP inputs (`BaseLinearization`, `Weights`, `Bounds`) and its two forms
  (`build_dense`, `build_sparse`), as `services.planning.qp.QpProblem`s.
* `core`: `MpcCore`, a tick as `begin(state, horizon, now) -> IrmRequest | refusal` and
  `finish(answer | None) -> BasePlan` (or `step()` in-process): prediction, nominal, fallbacks, refusals.
* `fallback`: `FallbackGrid`, the in-process grid IRM the core falls back to (a map file).
* `service`: the Zenoh shell: decode, begin, ask the IRM, finish, encode and publish.

Shared with the other base planners (services.planning): the base models (`dynamics`), the EE horizon
(`horizon`), the IRM guide (`irm_guide`) and the QP as a value with its solvers (`qp`).
"""

from services.mpc.config import MpcConfig
from services.mpc.core import BasePlan, BaseState, IrmRequest, IrmSource, MpcCore
from services.mpc.costs import BaseLinearization, Bounds, Weights, build_dense, build_sparse
from services.mpc.errors import MpcError
from services.mpc.obstacles import Footprint, ObstacleMap

__all__ = [
    "BaseLinearization",
    "BasePlan",
    "BaseState",
    "Bounds",
    "Footprint",
    "IrmRequest",
    "IrmSource",
    "MpcConfig",
    "MpcCore",
    "MpcError",
    "ObstacleMap",
    "Weights",
    "build_dense",
    "build_sparse",
]
