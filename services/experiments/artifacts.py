"""The IRM artifacts the experiments need, built on first use and cached under artifacts/irm/.

`ensure_irm_artifacts()` returns (map path, weights path). A cached file is reused only when it loads for
this robot model (its hash) and format; otherwise it is rebuilt with fixed seeds, showing progress. The
sizes are the demo's: a map of DEMO_SAMPLES samples at the default resolutions (about a minute on 2 cores)
and a network trained on it by epochs, without a wall-time budget (DEMO_TRAIN_BUDGET_S = 0: a budget
that binds makes the weights depend on the machine's speed and load). `irmpc irm build` / `irmpc irm train` make the
full-size ones (artifacts/irm/grid.npz, learned.safetensors): `choose_irm_artifacts` takes those when they
load for this robot (`irmpc run`, `compare`), the demo ones otherwise, and says which it took.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from irm_model.errors import IrmError
from services.errors import ServicesError
from sim.robot import Robot, load_robot

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "irm"
DEMO_MAP = ARTIFACTS / "demo-grid.npz"
DEMO_WEIGHTS = ARTIFACTS / "demo-learned.safetensors"
BUILT_MAP = ARTIFACTS / "grid.npz"  # irm_model.grid.DEFAULT_MAP_PATH: what `irmpc irm build` writes
BUILT_WEIGHTS = ARTIFACTS / "learned.safetensors"  # irm_model.learned.DEFAULT_WEIGHTS_PATH (`irm train`)
DEMO_SAMPLES = 20_000_000
DEMO_SEED = 0
DEMO_TRAIN_BUDGET_S = 0.0  # none: the same weights wherever the demo trains them (train.py's epochs)


def _map_ok(path: Path, robot_hash: str) -> bool:
    from irm_model.storage import read_meta

    if not path.is_file():
        return False
    try:
        meta = read_meta(path)
    except (IrmError, OSError, ValueError, KeyError):
        return False
    return meta.get("robot_hash") == robot_hash


def _weights_ok(path: Path, robot_hash: str, demo: bool = False) -> bool:
    from irm_model.learned import read_info

    if not path.is_file():
        return False
    try:
        info = read_info(path)
    except (IrmError, OSError, ValueError, KeyError):
        return False
    if info.robot_hash != robot_hash:
        return False
    # demo weights trained under a wall-time budget (the demo's before) are not the demo's: trained again
    return not demo or info.train_config.get("train", {}).get("time_budget_s") == DEMO_TRAIN_BUDGET_S


def build_map(path: Path, samples: int = DEMO_SAMPLES, seed: int = DEMO_SEED) -> Path:
    """Build and save a voxel IRM (progress bar on stderr)."""
    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid
    from irm_model.storage import save_grid

    robot = load_robot()
    t0 = time.perf_counter()
    print(
        f"building the voxel IRM: {samples:.0e} samples, seed {seed} -> {path}", file=sys.stderr, flush=True
    )
    result = build_grid(BuildConfig(samples=samples, seed=seed, threads=1), robot)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_grid(GridMap.from_build(result, robot.model_hash), path)
    print(
        f"  built in {time.perf_counter() - t0:.0f} s ({result.samples_per_s / 1e6:.2f} M samples/s)",
        file=sys.stderr,
        flush=True,
    )
    return path


def train_weights(map_path: Path, path: Path, budget_s: float = DEMO_TRAIN_BUDGET_S) -> Path:
    """Train the network on a map and save its weights (progress bar on stderr)."""
    from irm_model.storage import load_grid
    from irm_model.train import TrainConfig, train_from_map

    robot = load_robot()
    t0 = time.perf_counter()
    print(
        f"training the learned IRM on {map_path.name} ("
        + (f"budget {budget_s:.0f} s" if budget_s > 0 else "by epochs, no time budget")
        + f") -> {path}",
        file=sys.stderr,
        flush=True,
    )
    grid_map = load_grid(map_path, robot.model_hash)
    result = train_from_map(
        grid_map,
        robot_hash=robot.model_hash,
        config=TrainConfig(time_budget_s=budget_s, seed=DEMO_SEED),
        out=path,
    )
    f1 = result.metrics.get("test", {}).get("f1", result.metrics.get("f1"))
    print(f"  trained in {time.perf_counter() - t0:.0f} s (held-out F1 {f1})", file=sys.stderr, flush=True)
    return path


@dataclass(frozen=True)
class IrmArtifacts:
    """The map and weights a run uses, and where each came from ("--map", "irmpc irm build", "demo")."""

    map_path: Path | None
    weights_path: Path | None
    map_origin: str = ""
    weights_origin: str = ""

    def describe(self) -> str:
        """One line for people: which map and network, from where."""
        m = f"map {self.map_path} ({self.map_origin})" if self.map_path else "no IRM map"
        w = f"network {self.weights_path} ({self.weights_origin})" if self.weights_path else "no network"
        return f"IRM: {m}; {w}"


def choose_robot_artifacts(
    robot: Robot, map_path: Path | None, weights_path: Path | None, *, need_map: bool, need_weights: bool
) -> IrmArtifacts:
    """What a run of a robot other than the default uses: the given files, else the ones `irmpc irm build
    --robot R` / `irm train --robot R` wrote for it; there are no demo files of other robots, so a missing
    one is a ServicesError saying how to make it."""
    from irm_model.grid import default_map_path
    from irm_model.learned import default_weights_path

    map_origin = "--map" if map_path is not None else ""
    weights_origin = "--weights" if weights_path is not None else ""
    if need_map and map_path is None:
        built = default_map_path(robot)
        if not _map_ok(built, robot.model_hash):
            raise ServicesError(
                f"no IRM map of robot {robot.name} at {built}: build one with `irmpc irm build --robot "
                f"{robot.name}` or give --map"
            )
        map_path, map_origin = built, f"irmpc irm build --robot {robot.name}"
    if need_weights and weights_path is None:
        built = default_weights_path(robot)
        if not _weights_ok(built, robot.model_hash):
            raise ServicesError(
                f"no IRM network of robot {robot.name} at {built}: train one with `irmpc irm train --robot "
                f"{robot.name}` or give --weights"
            )
        weights_path, weights_origin = built, f"irmpc irm train --robot {robot.name}"
    return IrmArtifacts(map_path, weights_path if need_weights else None, map_origin, weights_origin)


def choose_irm_artifacts(
    map_path: Path | None,
    weights_path: Path | None,
    *,
    need_map: bool,
    need_weights: bool,
    prefer_built: bool = True,
    built_map: Path = BUILT_MAP,
    built_weights: Path = BUILT_WEIGHTS,
) -> IrmArtifacts:
    """What a run uses: the given files; else (with `prefer_built`) the ones `irmpc irm build` /
    `irmpc irm train` wrote, when they load for this robot; else the demo ones (built when missing)."""
    robot_hash = load_robot().model_hash
    map_origin = "--map" if map_path is not None else ""
    weights_origin = "--weights" if weights_path is not None else ""
    if need_map and map_path is None and prefer_built and _map_ok(built_map, robot_hash):
        map_path, map_origin = built_map, "irmpc irm build"
    if need_weights and weights_path is None and prefer_built and _weights_ok(built_weights, robot_hash):
        weights_path, weights_origin = built_weights, "irmpc irm train"
    if (need_map and map_path is None) or (need_weights and weights_path is None):
        demo_map, demo_weights = ensure_irm_artifacts(need_weights=need_weights and weights_path is None)
        if map_path is None:
            map_path, map_origin = demo_map, "demo"
        if need_weights and weights_path is None:
            weights_path, weights_origin = demo_weights, "demo"
    return IrmArtifacts(map_path, weights_path if need_weights else None, map_origin, weights_origin)


def ensure_irm_artifacts(need_weights: bool = True) -> tuple[Path, Path | None]:
    """(map, weights or None): the cached demo artifacts, built first when missing or stale."""
    robot_hash = load_robot().model_hash
    if not _map_ok(DEMO_MAP, robot_hash):
        build_map(DEMO_MAP)
    weights = None
    if need_weights:
        if not _weights_ok(DEMO_WEIGHTS, robot_hash, demo=True):
            train_weights(DEMO_MAP, DEMO_WEIGHTS)
        weights = DEMO_WEIGHTS
    return DEMO_MAP, weights
