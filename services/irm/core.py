"""The IRM service's pure core: answer IRM queries with the active backend, fall back to the grid.

`IrmServiceCore.answer(T_world_ee (K,4,4), base_xy_yaw (K,3), sigma_m, centroid_spec) -> IrmResult`:
per horizon step k, the score and its gradient d score / d(x, y, yaw) at the predicted base pose, and the
centroid of good base poses around it (services.planning.irm_guide.BackendIrm's definition, so the service and the
MPC's in-process fallback agree: on a local lattice of (x, y, yaw) around the predicted pose, weights =
score / local best (below `good_fraction` of it: 0) × exp(-d²/2σ²) × exp(-Δyaw²/2σ_yaw²); x, y the
weighted mean, yaw the weighted circular mean; the predicted pose itself where nothing is reachable).
Optionally the map slice of step 0 (best yaw per cell) for the replay's heat map.

Backends: `requested` is what the operator asked for (`--backend`, or a BackendSwitch at run time);
`active` is who answers. The grid is the fallback. The core falls back to it, and says why in every
answer (`fallback_reason`) and in its status, when the learned weights

* are missing, corrupt or for another robot model (at start or at a switch: `learned_error`),
* give non-finite values or raise (that query is answered again by the grid),
* miss the latency budget `latency_budget_ms` on `latency_strikes` answers in a row (0: no budget, for
  lockstep runs: how long an answer took on this machine must never change what the run does).

A switch takes effect at the next answer (queries are served one at a time; the backend to switch to is
loaded first, so answers never stop). Bad queries (NaN, shapes, another robot) get an error result with
the reason and no values. Thread-safe: the Zenoh shell calls `answer` and `switch` from its threads.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from irm_model.backend import BaseGrid, IrmBackend, check_pairs
from irm_model.errors import IrmError
from irm_model.grid import GridBackend, UnreachableWarning
from irm_model.learned import LearnedBackend
from irm_model.storage import read_meta
from services.errors import ServicesError
from services.planning.horizon import orthonormality_error
from services.planning.irm_guide import BackendIrm
from sim.robot import Robot, load_robot

BACKENDS: tuple[str, ...] = ("learned", "grid")
FALLBACK = "grid"


@dataclass(frozen=True)
class CentroidSpec:
    """The local lattice the centroid is taken on (defaults = services.mpc.config.IrmConfig's)."""

    half_m: float = 0.6  # half-size in x and y around the predicted base [m]
    n_xy: int = 7  # lattice points per axis
    half_yaw_rad: float = 1.2  # yaw half-range around the predicted yaw [rad]
    n_yaw: int = 7
    sigma_yaw_rad: float = 0.6  # Gaussian width of the weights in yaw [rad]
    good_fraction: float = 0.5  # poses below this fraction of the local best weigh nothing


@dataclass(frozen=True)
class MapSpec:
    """The map slice returned with step 0 (`want_map`): a square window around the predicted base."""

    radius_m: float = 1.0  # half-size when the query gives none [m]
    resolution_m: float = 0.1
    nyaw: int = 16  # yaws evaluated per cell; the answer keeps the best (MapGeometry nyaw = 1)


@dataclass(frozen=True)
class QueryLimits:
    """The most a query may ask for; beyond, an error answer names the field, its value and the limit
    (counted as `errors` and `limit/<field>`). The MPC asks for 20 steps, sigma 0.3 m and a 1 m map."""

    max_steps: int = 200  # horizon length = EE poses = base poses per query
    max_map_radius_m: float = 3.0  # half-size of the map window (want_map)
    max_map_cells: int = 10_000  # cells of that window at the map's resolution ((2r / res)², 3600 at 3 m)
    max_sigma_m: float = 5.0  # Gaussian width around the predicted base
    max_abs_position_m: float = 1.0e4  # EE and base positions in the world


@dataclass(frozen=True)
class CoreConfig:
    # one 10 Hz MPC period: a slower learned answer is a strike against it; 0: no budget (lockstep)
    latency_budget_ms: float = 100.0
    latency_strikes: int = 3  # strikes in a row before falling back to the grid
    centroid: CentroidSpec = field(default_factory=CentroidSpec)
    map: MapSpec = field(default_factory=MapSpec)
    limits: QueryLimits = field(default_factory=QueryLimits)


@dataclass
class MapSlice:
    """Scores (nx, ny) of the best yaw over a window of base positions; cell (i, j) centred at
    (x0_m + (i + 0.5)·res, y0_m + (j + 0.5)·res)."""

    x0_m: float
    y0_m: float
    resolution_m: float
    scores: np.ndarray  # (nx, ny) float32


@dataclass
class IrmResult:
    """One answer. Arrays have K rows (none when `status` is "error")."""

    backend: str  # who answered: "grid" | "learned" | "" (error)
    status: str  # "ok" | "degraded" (a fallback answered) | "error" (no values)
    fallback_reason: str  # why a fallback answered / why there are no values; "" when none
    score: np.ndarray  # (K,)
    grad: np.ndarray  # (K, 3) d score / d(x m, y m, yaw rad)
    centroid: np.ndarray  # (K, 3) (x m, y m, yaw rad)
    compute_ms: float
    map: MapSlice | None = None

    @staticmethod
    def error(reason: str, compute_ms: float = 0.0) -> IrmResult:
        z = np.zeros(0)
        return IrmResult("", "error", reason, z, np.zeros((0, 3)), np.zeros((0, 3)), compute_ms)


@dataclass(frozen=True)
class CoreState:
    requested: str
    active: str
    fallback_reason: str
    counters: dict[str, int]


LearnedLoader = Callable[[], IrmBackend]


class IrmServiceCore:
    """See the module docstring.

    Args:
        grid: the grid backend (the fallback), or None when its map could not be loaded (`grid_error`).
        learned_loader: builds the learned backend (loads its weights); called at start when `requested`
            is "learned" and again at each switch to "learned". None: learned unavailable.
        requested: the backend asked for, one of BACKENDS.
        robot_hash: the robot model this service serves (queries for another are refused).
    """

    def __init__(
        self,
        grid: IrmBackend | None,
        learned_loader: LearnedLoader | None,
        requested: str = "learned",
        *,
        robot_hash: str,
        config: CoreConfig | None = None,
        grid_error: str = "",
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if requested not in BACKENDS:
            raise ServicesError(f"unknown IRM backend {requested!r}; valid: {', '.join(BACKENDS)}")
        self.config = config or CoreConfig()
        self.robot_hash = robot_hash
        self._grid = grid
        self._grid_error = grid_error or ("" if grid is not None else "no grid map loaded")
        self._learned_loader = learned_loader
        self._learned: IrmBackend | None = None
        self._learned_error = ""
        self._learned_failed = False  # it gave non-finite values or raised: reload it at the next switch
        self._clock = clock
        self._lock = threading.Lock()  # guards the fields below
        self._switch_lock = threading.Lock()  # one switch at a time
        self._requested = requested
        self._active = ""
        self._reason = ""
        self._strikes = 0
        self._counters: dict[str, int] = {
            "answers": 0,
            "answers/grid": 0,
            "answers/learned": 0,
            "errors": 0,
            "fallbacks": 0,
            "switches": 0,
            "switches_refused": 0,
            "latency_misses": 0,
        }
        self._centroiders: dict[tuple, BackendIrm] = {}
        self.switch(requested)
        if not self._active:
            raise ServicesError(
                f"no IRM backend can answer: grid: {self._grid_error}; learned: {self._learned_error}"
            )

    # --- state -------------------------------------------------------------------------------------
    @property
    def active(self) -> str:
        return self._active

    @property
    def requested(self) -> str:
        return self._requested

    @property
    def fallback_reason(self) -> str:
        return self._reason

    def state(self) -> CoreState:
        with self._lock:
            return CoreState(self._requested, self._active, self._reason, dict(self._counters))

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    def _fall_back(self, reason: str) -> None:
        """Under self._lock: make the grid answer from now on, and say why."""
        if self._active != FALLBACK:
            self._count("fallbacks")
        self._active = FALLBACK if self._grid is not None else ""
        self._reason = reason
        self._strikes = 0

    def backend(self, name: str) -> IrmBackend | None:
        return self._grid if name == "grid" else self._learned

    def switch(self, name: str) -> str:
        """Ask for backend `name` (a BackendSwitch). Returns the backend that answers from now on.

        Switching to "learned" loads its weights first when they are not loaded yet or failed at run time
        (a retrained file is picked up then); if that fails the grid keeps answering and the reason is
        kept. An unknown name is refused (ServicesError listing the valid ones).
        """
        if name not in BACKENDS:
            with self._lock:
                self._count("switches_refused")
            raise ServicesError(f"unknown IRM backend {name!r}; valid: {', '.join(BACKENDS)}")
        with self._switch_lock:
            learned, learned_error = self._learned, self._learned_error
            if name == "learned" and (learned is None or self._learned_failed):
                # load (or reload, after it failed at run time): the grid keeps answering meanwhile
                learned, learned_error = self._load_learned()
            with self._lock:
                self._requested = name
                if learned is not self._learned:
                    self._learned_failed = False
                self._learned, self._learned_error = learned, learned_error
                self._strikes = 0
                if self._active:
                    self._count("switches")
                if name == "learned" and learned is not None:
                    self._active, self._reason = "learned", ""
                elif name == "grid" and self._grid is not None:
                    self._active, self._reason = "grid", ""
                elif name == "learned":
                    self._fall_back(f"learned backend unavailable: {learned_error}")
                else:  # grid asked for but absent: keep the learned one if it works
                    self._active = "learned" if learned is not None else ""
                    self._reason = f"grid backend unavailable: {self._grid_error}"
            return self._active

    def _load_learned(self) -> tuple[IrmBackend | None, str]:
        if self._learned_loader is None:
            return None, "no learned weights configured"
        try:
            backend = self._learned_loader()
        except (IrmError, ServicesError, OSError, RuntimeError, ValueError) as exc:
            return None, str(exc)
        if backend.robot_hash != self.robot_hash:
            return None, f"weights for robot model {backend.robot_hash}, this robot is {self.robot_hash}"
        try:  # warm up (first-call allocations) and check it gives finite values
            T = np.eye(4)
            T[:3, 3] = (0.6, 0.0, 0.8)
            s, g = backend.score_and_grad(T[None], np.zeros((1, 3)))
        except Exception as exc:  # noqa: BLE001 - any failure of the net means: not usable
            return None, f"learned backend fails on a test query: {type(exc).__name__}: {exc}"
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(g))):
            return None, "learned backend gives non-finite values on a test query"
        return backend, ""

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def reject(self, reason: str) -> IrmResult:
        """An error result for a query refused before it reached the core (counted as an error)."""
        with self._lock:
            self._count("errors")
        return IrmResult.error(reason)

    # --- answers -----------------------------------------------------------------------------------
    def answer(
        self,
        T_world_ee: np.ndarray,
        base_xy_yaw: np.ndarray,
        sigma_m: float,
        centroid_spec: CentroidSpec | None = None,
        *,
        want_map: bool = False,
        map_radius_m: float = 0.0,
    ) -> IrmResult:
        """Answer one query (see the module docstring); never raises on bad input: an error result."""
        t0 = self._clock()
        over = self.over_limit(len(base_xy_yaw), sigma_m, map_radius_m if want_map else 0.0)
        if over is not None:
            return self.refuse_over_limit(over, 1e3 * (self._clock() - t0))
        try:
            T, b = self._check(T_world_ee, base_xy_yaw, sigma_m)
        except IrmError as exc:
            with self._lock:
                self._count("errors")
            return IrmResult.error(f"bad query: {exc}", 1e3 * (self._clock() - t0))
        spec = centroid_spec or self.config.centroid
        with self._lock:  # one snapshot: a switch during this answer must not relabel it
            name, reason, requested = self._active, self._reason, self._requested
        if name != requested and not reason:
            reason = f"{name} answers while {requested} is requested"
        args = (T, b, sigma_m, spec, want_map, map_radius_m)
        result, problem = self._evaluate(self.backend(name), name, *args)
        elapsed_ms = 1e3 * (self._clock() - t0)
        if problem and name != FALLBACK and self._grid is not None:
            # the learned backend failed on this query: the grid answers it, and the ones after it
            with self._lock:
                self._learned_failed = True
                self._fall_back(f"{name} backend {problem}")
                reason = self._reason
            name = FALLBACK
            result, problem = self._evaluate(self._grid, name, *args)
        elif name == "learned" and not problem and self.config.latency_budget_ms > 0:
            with self._lock:
                budget = self.config.latency_budget_ms
                if elapsed_ms > budget:
                    self._count("latency_misses")
                    self._strikes += 1
                    if self._strikes >= self.config.latency_strikes:
                        self._fall_back(
                            f"learned backend missed the latency budget: {elapsed_ms:.1f} ms > {budget:g} ms "
                            f"on {self._strikes} answers in a row"
                        )
                else:
                    self._strikes = 0
        if problem or result is None:
            with self._lock:
                self._count("errors")
            return IrmResult.error(f"{name or 'no'} backend {problem}", 1e3 * (self._clock() - t0))
        result.fallback_reason = reason
        result.status = "degraded" if reason else "ok"  # degraded: a fallback answered, and says why
        result.compute_ms = 1e3 * (self._clock() - t0)
        with self._lock:
            self._count("answers")
            self._count(f"answers/{name}")
        return result

    def refuse_over_limit(self, over: tuple[str, str], compute_ms: float = 0.0) -> IrmResult:
        """The error result for a query beyond a limit (`over_limit`'s answer), counted."""
        field_name, text = over
        with self._lock:
            self._count("errors")
            self._count(f"limit/{field_name}")
        return IrmResult.error(f"query beyond limits: {text}", compute_ms)

    def over_limit(self, n_steps: int, sigma_m: float, map_radius_m: float) -> tuple[str, str] | None:
        """(field, "field = value exceeds the limit") for the first query field beyond QueryLimits, else
        None. Positions are checked with the query's poses (`_check`)."""
        lim = self.config.limits
        res = self.config.map.resolution_m
        if n_steps > lim.max_steps:
            return "steps", f"steps = {n_steps} (EE and base poses) exceeds the limit {lim.max_steps}"
        if np.isfinite(sigma_m) and sigma_m > lim.max_sigma_m:
            return "sigma_m", f"sigma_m = {sigma_m:g} m exceeds the limit {lim.max_sigma_m:g} m"
        if not np.isfinite(map_radius_m) or map_radius_m > lim.max_map_radius_m:
            return (
                "map_radius_m",
                f"map_radius_m = {map_radius_m:g} m exceeds the limit {lim.max_map_radius_m:g} m",
            )
        cells = int(round(2 * max(map_radius_m, 0.0) / res)) ** 2
        if cells > lim.max_map_cells:
            return (
                "map_cells",
                f"map of {cells} cells (map_radius_m = {map_radius_m:g} m at resolution {res:g} m) exceeds "
                f"the limit {lim.max_map_cells} cells",
            )
        return None

    def _check(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray, sigma_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        T = np.asarray(T_world_ee, dtype=np.float64)
        b = np.asarray(base_xy_yaw, dtype=np.float64)
        if (
            T.ndim == 3
            and T.shape[1:] == (4, 4)
            and b.shape == (len(T), 3)
            and len(b)
            and math.isfinite(sigma_m)
            and sigma_m > 0
        ):  # every MPC query: the checks below in one pass over the poses, their errors by the checks
            far = _finite_far(T, b)  # the largest |position| coordinate; NaN when a value is not finite
            if far <= self.config.limits.max_abs_position_m and orthonormality_error(T) <= 1e-3:
                return T, b
        if T.ndim != 3 or b.ndim != 2 or len(T) != len(b):
            raise IrmError(
                f"want T_world_ee (K, 4, 4) and base_xy_yaw (K, 3) of one length, got {T.shape} and {b.shape}"
            )
        if len(b) == 0:
            raise IrmError("empty horizon (K = 0)")
        bad_T = ~np.all(np.isfinite(T.reshape(len(T), -1)), axis=1) if T.shape[1:] == (4, 4) else None
        bad_b = ~np.all(np.isfinite(b), axis=1) if b.shape[1:] == (3,) else None
        if bad_T is not None and bad_b is not None and (bad_T.any() or bad_b.any()):
            steps = np.flatnonzero(bad_T | bad_b)
            raise IrmError(
                f"non-finite EE or base pose (NaN or inf) at step(s) {steps[:10].tolist()}"
                + ("..." if len(steps) > 10 else "")
            )
        if not (np.isfinite(sigma_m) and sigma_m > 0):
            raise IrmError(f"sigma_m must be finite and > 0 m, got {sigma_m}")

        T, b = check_pairs(T, b)
        far = max(float(np.abs(T[:, :3, 3]).max()), float(np.abs(b[:, :2]).max()))
        if far > self.config.limits.max_abs_position_m:
            raise IrmError(
                f"a position of {far:g} m exceeds the limit {self.config.limits.max_abs_position_m:g} m"
            )
        orth = orthonormality_error(T)
        if orth > 1e-3:
            raise IrmError(
                f"EE rotations are not orthonormal (|R Rᵀ - I| = {orth:.2g}); normalize the quaternions"
            )
        return T, b

    def _centroider(self, backend: IrmBackend, sigma_m: float, spec: CentroidSpec) -> BackendIrm:
        key = (id(backend), float(sigma_m), spec)
        c = self._centroiders.get(key)
        if c is None:
            if len(self._centroiders) > 32:
                self._centroiders.clear()
            c = BackendIrm(
                backend,
                sigma_m=float(sigma_m),
                sigma_yaw_rad=spec.sigma_yaw_rad,
                half_m=spec.half_m,
                n_xy=spec.n_xy,
                half_yaw_rad=spec.half_yaw_rad,
                n_yaw=spec.n_yaw,
                good_fraction=spec.good_fraction,
            )
            self._centroiders[key] = c
        return c

    def _evaluate(
        self,
        backend: IrmBackend | None,
        name: str,
        T: np.ndarray,
        b: np.ndarray,
        sigma_m: float,
        spec: CentroidSpec,
        want_map: bool,
        map_radius_m: float,
    ) -> tuple[IrmResult | None, str]:
        """(result, "") or (None, what went wrong) for one backend."""
        if backend is None:
            return None, "is not loaded"
        try:
            score, grad, centroid = self._centroider(backend, sigma_m, spec).score_grad_centroid(T, b)
            slice_ = self._map(backend, T[0], b[0], map_radius_m) if want_map else None
        except Exception as exc:  # noqa: BLE001 - a failing backend is a reason to fall back, never a crash
            return None, f"raised {type(exc).__name__}: {exc}"
        finite = np.isfinite(score).all() and np.isfinite(grad).all() and np.isfinite(centroid).all()
        if slice_ is not None:
            finite = finite and np.isfinite(slice_.scores).all()
        if not finite:
            return None, "gave non-finite values (NaN or inf)"
        score = np.clip(np.asarray(score, dtype=np.float64), 0.0, 1.0)
        return IrmResult(name, "ok", "", score, np.asarray(grad, np.float64), centroid, 0.0, slice_), ""

    def _map(self, backend: IrmBackend, T: np.ndarray, b: np.ndarray, radius_m: float) -> MapSlice:
        m = self.config.map
        radius = float(radius_m) if radius_m > 0 else m.radius_m
        n = max(1, int(round(2 * radius / m.resolution_m)))
        grid = BaseGrid.around(float(b[0]), float(b[1]), n * m.resolution_m, m.resolution_m, m.nyaw)
        # a map to show: the grid's compiled slice (its scores but within an ulp of a bin boundary)
        slicer = backend.slice_compiled if isinstance(backend, GridBackend) else backend.slice
        scores = slicer(T, grid).max(axis=2).astype(np.float32)  # (nx, ny): best yaw
        return MapSlice(
            grid.x0_m - 0.5 * m.resolution_m, grid.y0_m - 0.5 * m.resolution_m, m.resolution_m, scores
        )


@numba.njit(cache=True)
def _finite_far(T, b):  # noqa: ANN001, ANN202 - numba: the types of the call
    """max(|T[:, :3, 3]|, |b[:, :2]|) of poses (K, 4, 4) and bases (K, 3) whose values are all finite
    (IrmServiceCore._check's), else NaN."""
    far = 0.0
    for k in range(T.shape[0]):
        for i in range(4):
            for j in range(4):
                if not math.isfinite(T[k, i, j]):
                    return math.nan
        for i in range(3):
            if not math.isfinite(b[k, i]):
                return math.nan
        far = max(far, abs(T[k, 0, 3]), abs(T[k, 1, 3]), abs(T[k, 2, 3]), abs(b[k, 0]), abs(b[k, 1]))
    return far


def _of_another_robot(map_path: str | Path | None, robot: Robot) -> bool:
    """Whether the map file exists, reads, and names another robot model than `robot`."""
    if map_path is None or not Path(map_path).is_file():
        return False
    try:
        return read_meta(Path(map_path)).get("robot_hash") != robot.model_hash
    except Exception:  # noqa: BLE001 - unreadable: the usual grid_error path says why
        return False


def load_core(
    requested: str,
    *,
    map_path: str | Path | None = None,
    weights_path: str | Path | None = None,
    device: str = "cpu",
    config: CoreConfig | None = None,
    robot: Robot | None = None,
) -> IrmServiceCore:
    """The core with the grid map and the learned weights from files (irm_model's defaults for `robot`
    when None; robot default: the Panda on the Scout). A map of another robot is refused: ServicesError
    naming both robots (irm_model's check), never a service answering with another arm's reach."""
    robot = robot or load_robot()
    grid, grid_error = None, ""
    try:
        grid = GridBackend.from_file(map_path, robot)
    except IrmError as exc:
        if _of_another_robot(map_path, robot):
            raise ServicesError(str(exc)) from None
        grid_error = str(exc)
    warnings.simplefilter("ignore", UnreachableWarning)  # an all-zero slice is a valid answer here

    def learned_loader() -> IrmBackend:
        return LearnedBackend(weights_path, robot=robot, device=device)

    return IrmServiceCore(
        grid, learned_loader, requested, robot_hash=robot.model_hash, config=config, grid_error=grid_error
    )
