"""Building the voxel map: seeded joint samples, batched FK + Jacobian + manipulability, voxelization.

The build streams chunks of `chunk` configurations through `BatchKinematics` (CUDA when present) and
reduces them into two dense tensors over the core voxels (cell × φ0-bin, see irm_model/voxel.py): the
sample count (`index_add_`) and the best Yoshikawa manipulability (`scatter_reduce_(..., "amax")`).
Memory is those two tensors (8 bytes a voxel: ~0.84 GB at the defaults), the samples' (r, z) extent per
cell (16 bytes a cell) and one chunk, whatever the
number of samples, so 1e9 samples need no more than 1e6.

Score normalization (Vahrenkamp et al. 2013, as Jauhri et al. 2022 use it): a voxel's score is its best
manipulability divided by the best manipulability in the whole map (clamped below at `SCORE_FLOOR`
where reachable, so reachability = score > 0); unreachable voxels score 0.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from irm_model.errors import IrmError
from irm_model.voxel import VoxelSpec, build_voxel_index, circular_window_max
from sim.batch_kinematics import BatchKinematics
from sim.robot import Robot, load_robot

SCORE_FLOOR = 1e-3  # the smallest score of a reachable voxel (float16 keeps it well above 0)
DEFAULT_CHUNK = 16384  # BatchKinematics's own chunk: measured fastest under torch.compile on CPU


@dataclass(frozen=True)
class BuildConfig:
    """What a build is asked to do. `device`: "auto" (CUDA when present), "cpu" or "cuda[:i]"."""

    samples: int = 100_000_000
    seed: int = 0
    position_res_m: float = 0.05
    angle_res_rad: float = math.pi / 8
    azimuth_bins: int = 64
    device: str = "auto"
    compile: bool = True
    chunk: int = DEFAULT_CHUNK
    progress: bool = True
    threads: int | None = None  # CPU threads for torch (None: torch's default; 1 on a contended machine)


@dataclass
class BuildResult:
    """The raw outcome of a build, before it becomes a GridMap (irm_model/grid.py)."""

    spec: VoxelSpec
    cells: np.ndarray  # (N,) int64, occupied (r, z, R_rel) cells, ascending
    score: np.ndarray  # (N, azimuth_bins) float16 in [0, 1]
    count: np.ndarray  # (N,) int64 samples that fell in each cell (over all φ0)
    extent: np.ndarray  # (N, 4) uint8 samples' (r_lo, r_hi, z_lo, z_hi) within the cell, 1/255 of it
    manip_max: float  # the normalization: best manipulability over the map
    samples: int
    seed: int
    device: str
    compiled: bool
    build_time_s: float  # wall time of the whole build, compile included
    compile_time_s: float  # first chunk's time (compilation when compiled)
    samples_per_s: float  # throughput after the first chunk, voxelization included
    robot_name: str = ""  # the robot built for (sim.robot.Robot.name)


def resolve_device(device: str) -> torch.device:
    """ "auto" -> cuda when available, else cpu; other names are checked."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise IrmError(f"unknown device {device!r}; valid: auto, cpu, cuda[:i]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise IrmError(f"device {device!r} asked for but CUDA is not available; valid: auto, cpu")
    if dev.type not in ("cpu", "cuda"):
        raise IrmError(f"unsupported device {device!r}; valid: auto, cpu, cuda[:i]")
    return dev


class VoxelAccumulator:
    """Dense per-voxel sample count and best manipulability, reduced chunk by chunk."""

    def __init__(self, spec: VoxelSpec, device: torch.device, total_samples: int) -> None:
        self.spec = spec
        n = spec.n_voxels
        count_dtype = torch.int32 if total_samples < 2**31 - 1 else torch.int64
        self.count = torch.zeros(n, dtype=count_dtype, device=device)
        self.manip_best = torch.full((n,), -1.0, dtype=torch.float32, device=device)  # -1: empty
        # per cell: min and max of the samples' position within the (r, z) cell, [r_lo, z_lo] / [r_hi, z_hi]
        self.within_lo = torch.full((spec.n_cells * 2,), 2.0, dtype=torch.float32, device=device)
        self.within_hi = torch.full((spec.n_cells * 2,), -1.0, dtype=torch.float32, device=device)
        self._ones = torch.ones(0, dtype=count_dtype, device=device)
        self._rz = torch.tensor([0, 1], device=device)

    def add(self, voxel: torch.Tensor, manipulability: torch.Tensor, within: torch.Tensor) -> None:
        """Reduce one chunk: voxel (B,) int64 core indices, manipulability (B,), position in cell (B, 2)."""
        if self._ones.numel() != voxel.numel():
            self._ones = torch.ones(voxel.numel(), dtype=self.count.dtype, device=self.count.device)
        self.count.index_add_(0, voxel, self._ones)
        self.manip_best.scatter_reduce_(0, voxel, manipulability.float(), reduce="amax", include_self=True)
        idx = ((voxel // self.spec.azimuth_bins)[:, None] * 2 + self._rz).reshape(-1)
        w = within.float().reshape(-1)
        self.within_lo.scatter_reduce_(0, idx, w, reduce="amin", include_self=True)
        self.within_hi.scatter_reduce_(0, idx, w, reduce="amax", include_self=True)

    def extent(self, cells_t: torch.Tensor) -> np.ndarray:
        """(N, 4) uint8 sample extent (r_lo, r_hi, z_lo, z_hi) within each cell, in 1/255 of the cell."""
        lo = self.within_lo.view(-1, 2)[cells_t].cpu().numpy()
        hi = self.within_hi.view(-1, 2)[cells_t].cpu().numpy()
        lo8 = np.clip(np.floor(lo * 255), 0, 255).astype(np.uint8)
        hi8 = np.clip(np.ceil(hi * 255), 0, 255).astype(np.uint8)
        return np.stack((lo8[:, 0], hi8[:, 0], lo8[:, 1], hi8[:, 1]), axis=1)

    def finalize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        """(cells, score (N, azimuth_bins) float16, count per cell, manip_max, extent (N, 4) uint8)."""
        spec = self.spec
        nphi = spec.azimuth_bins
        count = self.count.view(spec.n_cells, nphi)
        per_cell = count.sum(dim=1, dtype=torch.int64)
        cells_t = torch.nonzero(per_cell > 0).squeeze(1)
        manip = self.manip_best.view(spec.n_cells, nphi)[cells_t].cpu().numpy()  # (N, nphi) by φ0
        cells = cells_t.cpu().numpy().astype(np.int64)
        n_cell = per_cell[cells_t].cpu().numpy()
        extent = self.extent(cells_t)
        if len(cells) == 0:
            return cells, np.zeros((0, nphi), np.float16), n_cell, 0.0, extent
        d_lo, d_hi = spec.azimuth_offsets()
        best = circular_window_max(manip, d_lo, d_hi)  # (N, nphi) by reachable azimuth
        manip_max = float(manip.max())
        if not manip_max > 0:
            raise IrmError("every sample was singular (manipulability 0): cannot normalize the map")
        score = np.where(best >= 0.0, np.maximum(best / manip_max, SCORE_FLOOR), 0.0)
        return cells, score.astype(np.float16), n_cell, manip_max, extent


def _voxelizer(
    kin: BatchKinematics, spec: VoxelSpec
) -> Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    def voxelize(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        state = kin.compute(q)
        voxel, within = build_voxel_index(spec, state.R_armbase_ee, state.p_armbase_ee, q[:, 0])
        return voxel, state.manipulability, within

    return voxelize


def build_grid(config: BuildConfig, robot: Robot | None = None) -> BuildResult:
    """Sample `config.samples` configurations uniformly within the joint limits and voxelize them.

        Deterministic for a given (seed, chunk, device). On a CPU that other processes load, one thread
    (`threads=1`) was measured ~10x faster than two (2 cores, load ~3: 0.43 vs 0.04 M samples/s eager): the
    small per-chunk kernels wait on a descheduled OpenMP thread. Compilation (`torch.compile`) falls back to eager
        with a warning when it fails.
    """
    robot = robot or load_robot()
    if config.samples < 1:
        raise IrmError(f"samples must be >= 1, got {config.samples}")
    if config.chunk < 1:
        raise IrmError(f"chunk must be >= 1, got {config.chunk}")
    device = resolve_device(config.device)
    if config.threads is not None:
        if config.threads < 1:
            raise IrmError(f"threads must be >= 1, got {config.threads}")
        torch.set_num_threads(config.threads)
    spec = VoxelSpec.for_robot(robot, config.position_res_m, config.angle_res_rad, config.azimuth_bins)
    kin = BatchKinematics(robot, dtype=torch.float32, device=device, chunk=config.chunk)
    eager = _voxelizer(kin, spec)
    fn = torch.compile(eager, dynamic=False) if config.compile else eager
    compiled = config.compile
    acc = VoxelAccumulator(spec, device, config.samples)
    generator = torch.Generator(device=device).manual_seed(config.seed)

    t_start = time.perf_counter()
    done = 0
    first_chunk_s = 0.0
    t_steady = t_start
    with tqdm(
        total=config.samples, unit="sample", unit_scale=True, disable=not config.progress, desc="irm build"
    ) as bar:
        while done < config.samples:
            n = min(config.chunk, config.samples - done)
            q = kin.sample(n, generator)
            if n != config.chunk and compiled:
                voxel, manip, within = eager(q)  # the last, shorter chunk: no recompilation for one shape
            else:
                try:
                    voxel, manip, within = fn(q)
                except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to eager
                    if not compiled:
                        raise
                    warnings.warn(
                        f"torch.compile failed ({type(exc).__name__}: {exc}); running eager", stacklevel=2
                    )
                    fn, compiled = eager, False
                    voxel, manip, within = fn(q)
            acc.add(voxel, manip, within)
            done += n
            if done == n:
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                first_chunk_s = time.perf_counter() - t_start
                t_steady = time.perf_counter()
            bar.update(n)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t_end = time.perf_counter()
    steady_samples = done - min(config.chunk, done)
    steady_s = t_end - t_steady
    rate = steady_samples / steady_s if steady_samples > 0 and steady_s > 0 else done / (t_end - t_start)
    cells, score, count, manip_max, extent = acc.finalize()
    return BuildResult(
        spec=spec,
        cells=cells,
        score=score,
        count=count,
        extent=extent,
        manip_max=manip_max,
        samples=done,
        seed=config.seed,
        device=str(device),
        compiled=compiled,
        build_time_s=time.perf_counter() - t_start,
        compile_time_s=first_chunk_s,
        samples_per_s=rate,
        robot_name=robot.name,
    )
