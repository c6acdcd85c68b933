"""`irmpc irm SUBCOMMAND`: the inverse reachability map.

* `irmpc irm build [--robot NAME|FILE] [--samples 1e8] [--out artifacts/irm/grid.npz]`: sample, voxelize,
  store the grid map of the robot (default: the Panda-Scout; another robot's map goes to grid-<name>.npz).
* `irmpc irm show [--robot NAME|FILE] --ee x,y,z,roll,pitch,yaw --png OUT.png [--npz OUT.npz] [--backend grid|learned]`:
  the base map of one EE pose as a picture (and its arrays).

Sub-subcommands are entries of `SUBCOMMANDS` (name -> function adding its parser); each parser sets
`func`. Adding `train` / `eval` is one function each and one entry here.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import resource
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from irm_model.errors import IrmError
from services.commands.parsing import parse_floats, robot_from_flag
from services.errors import ServicesError


def _count(text: str) -> int:
    """'1e8' or '100000000' -> 100000000."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count such as 1e8, got {text!r}") from None
    if not (value >= 1 and math.isfinite(value) and value == int(value)):
        raise argparse.ArgumentTypeError(f"expected a whole count >= 1, got {text!r}")
    return int(value)


def _guarded(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn the IRM's own errors into the CLI's (message, exit code 2, no traceback)."""

    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except IrmError as exc:
            raise ServicesError(str(exc)) from None

    return run


def _peak_rss_bytes() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss if sys.platform == "darwin" else rss * 1024)


# -- build --------------------------------------------------------------------------------------------


def add_robot_arg(p: argparse.ArgumentParser) -> None:
    """`--robot NAME|FILE`: the robot description the map (or network) is for (as `irmpc kin --robot`)."""
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="robot: a shipped name or a robot file (default: panda_scout; see `irmpc info --robots`)",
    )


def _add_build(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from irm_model.grid import DEFAULT_MAP_PATH
    from irm_model.sampling import DEFAULT_CHUNK

    p = sub.add_parser("build", help="sample the arm, voxelize, store the grid map")
    add_robot_arg(p)
    p.add_argument("--samples", type=_count, default=100_000_000, help="joint samples (default 1e8)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--position-res", type=float, default=0.05, help="position bin [m] (default 0.05)")
    p.add_argument(
        "--angle-res",
        type=float,
        default=None,
        help="orientation bin [rad] (default: the robot file's [irm] angle_res_rad, else π/8)",
    )
    p.add_argument("--azimuth-bins", type=int, default=64, help="bins of the arm-base azimuth (default 64)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:i]")
    p.add_argument("--no-compile", action="store_true", help="run eager (no torch.compile)")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="samples per batch")
    p.add_argument(
        "--threads", type=int, help="torch CPU threads (default: torch's; 1 is faster on a busy machine)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"map file (default {DEFAULT_MAP_PATH}; grid-<robot>.npz beside it for another robot)",
    )
    p.add_argument(
        "--erode-orientation",
        type=int,
        default=None,
        metavar="M",
        help="keep a voxel only where M of its 6 orientation neighbours are reachable too (0: off; default: "
        "the robot file's [irm] erode_orientation, else 0; irm_model.grid.erode_orientation)",
    )
    p.add_argument(
        "--ik-check", action="store_true", help="confirm each occupied cell's centre by IK, drop the others"
    )
    p.add_argument("--ik-seeds", type=int, default=8, help="IK seeds per cell centre (with --ik-check)")
    p.add_argument(
        "--ik-agreement",
        type=_count,
        default=None,
        metavar="N",
        help="after the build, check the map against IK on N base poses per protocol (irm_model.evaluate."
        "grid_ik_agreement: of the poses it calls reachable IK should reach >= 95%%, of the others <= 5%%)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_guarded(run_build))
    return p


def run_build(args: argparse.Namespace) -> int:
    from irm_model.grid import GridMap, default_map_path, erode_orientation, ik_check_cells
    from irm_model.sampling import BuildConfig, build_grid
    from irm_model.storage import save_grid

    robot = robot_from_flag(args.robot)
    out = args.out or default_map_path(robot)
    angle_res = args.angle_res if args.angle_res is not None else robot.irm.angle_res_rad or math.pi / 8
    erode = args.erode_orientation if args.erode_orientation is not None else robot.irm.erode_orientation
    if not 0 <= erode <= 6:
        raise IrmError(
            f"--erode-orientation must be 0 (off) to 6 (all of a voxel's orientation neighbours), got {erode}"
        )
    config = BuildConfig(
        samples=args.samples,
        seed=args.seed,
        position_res_m=args.position_res,
        angle_res_rad=angle_res,
        azimuth_bins=args.azimuth_bins,
        device=args.device,
        compile=not args.no_compile,
        chunk=args.chunk,
        progress=not args.no_progress,
        threads=args.threads,
    )
    result = build_grid(config, robot)
    grid_map = GridMap.from_build(result, robot.model_hash)
    summary: dict = {}
    if erode:
        grid_map, summary["erode_orientation"] = erode_orientation(grid_map, erode)
    if args.ik_check:
        grid_map, summary["ik_check"] = ik_check_cells(
            grid_map, robot, n_seeds=args.ik_seeds, seed=args.seed, progress=not args.no_progress
        )
    if args.ik_agreement:
        from irm_model.evaluate import grid_ik_agreement
        from irm_model.grid import GridBackend

        t = time.perf_counter()
        agreement = grid_ik_agreement(
            GridBackend(grid_map, robot), robot, n=args.ik_agreement, seed=args.seed
        )
        summary["ik_agreement"] = dict(agreement, seconds=time.perf_counter() - t)
    t = time.perf_counter()
    path = save_grid(grid_map, out)
    summary.update(
        {
            "robot": robot.name,
            "robot_hash": robot.model_hash,
            "out": str(path),
            "file_bytes": path.stat().st_size,
            "save_s": time.perf_counter() - t,
            "samples": result.samples,
            "seed": result.seed,
            "device": result.device,
            "compiled": result.compiled,
            "build_time_s": result.build_time_s,
            "first_chunk_s": result.compile_time_s,
            "samples_per_s": result.samples_per_s,
            "peak_rss_bytes": _peak_rss_bytes(),
            "angle_res_rad": grid_map.spec.angle_res_rad,
            "occupied_cells": len(grid_map.cells),
            "occupied_voxels": grid_map.n_occupied_voxels,
            "lattice_voxels": grid_map.spec.n_voxels,
            "manip_max": grid_map.manip_max,
        }
    )
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{robot.name}: built {result.samples:.3g} samples in {result.build_time_s:.1f} s "
            f"({result.samples_per_s / 1e6:.2f} M samples/s after the first chunk, "
            f"{'compiled' if result.compiled else 'eager'}, {result.device}); "
            f"{len(grid_map.cells)} cells / {grid_map.n_occupied_voxels} voxels occupied; "
            f"peak RSS {summary['peak_rss_bytes'] / 2**30:.2f} GiB; wrote {path} ({summary['file_bytes'] / 1e6:.1f} MB)"
        )
        if "erode_orientation" in summary:
            e = summary["erode_orientation"]
            print(
                f"orientation erosion ({e['min_neighbours']} of 6 neighbours): kept {e['kept']} of {e['voxels']} "
                f"reachable voxels, {e['cells_removed']} cells left with none"
            )
        for protocol, a in summary.get("ik_agreement", {}).items():
            if isinstance(a, dict):
                print(
                    f"IK agreement ({protocol}, {a['n']} base poses, {a['ik_reachable_fraction']:.0%} reachable "
                    f"by IK): IK reaches {a['grid_ik_in_reachable']:.1%} of those the map calls reachable "
                    f"(>= 95% asked), {a['grid_ik_in_unreachable']:.1%} of the others (<= 5% asked)"
                )
    return 0


# -- show ---------------------------------------------------------------------------------------------


def _add_show(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("show", help="the base map of one EE pose as a picture (and arrays)")
    p.add_argument("--ee", required=True, help="EE pose in the world: x,y,z [m],roll,pitch,yaw [rad]")
    p.add_argument("--png", type=Path, required=True, help="picture to write")
    p.add_argument(
        "--npz",
        type=Path,
        help="also write the arrays x, y, yaw and, per [x, y, yaw] cell, score, reachable (the backend's "
        "verdict) and probability (P(reachable); the grid's verdict as 0/1)",
    )
    p.add_argument("--backend", default="grid", help="grid (default) or learned")
    add_robot_arg(p)
    p.add_argument("--map", type=Path, help="backend file (default: the backend's default path)")
    p.add_argument("--size", type=float, default=3.0, help="side of the square lattice [m] (default 3)")
    p.add_argument("--res", type=float, default=0.05, help="lattice resolution [m] (default 0.05)")
    p.add_argument("--nyaw", type=int, default=16, help="yaw bins (default 16)")
    p.add_argument("--top", type=int, default=5, help="best base poses to mark (default 5)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_guarded(run_show))
    return p


def run_show(args: argparse.Namespace) -> int:
    from irm_model.backend import BaseGrid, load_backend
    from irm_model.slicing import best_poses
    from sim.robot import make_transform

    ee = parse_floats(args.ee, 6, "--ee")
    if not (args.size > 0 and args.res > 0 and args.nyaw >= 1):
        raise ServicesError(
            f"--size and --res must be > 0 and --nyaw >= 1, got {args.size}, {args.res}, {args.nyaw}"
        )
    T_world_ee = make_transform(ee[:3], ee[3:])
    backend = load_backend(args.backend, args.map, robot=robot_from_flag(args.robot))
    grid = BaseGrid.around(float(ee[0]), float(ee[1]), args.size, args.res, args.nyaw)
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scores = backend.slice(T_world_ee, grid)
    slice_ms = 1e3 * (time.perf_counter() - t)
    for w in caught:
        print(f"irmpc irm show: warning: {w.message}", file=sys.stderr)
    # the backend's own verdict per cell (learned: P(reachable) > its threshold, not score > 0) and its
    # probability (the grid has none: its verdict as 0 / 1)
    T_all = np.broadcast_to(T_world_ee, (scores.size, 4, 4))
    reachable = backend.says_reachable(T_all, grid.poses()).reshape(scores.shape)
    reach_probability = getattr(backend, "reach_probability", None)
    probability = (
        reach_probability(T_all, grid.poses()).reshape(scores.shape)
        if reach_probability is not None
        else reachable.astype(np.float64)
    )
    top = best_poses(scores, grid, args.top, min_separation_m=2 * args.res)
    _plot(args.png, scores, grid, ee, top, backend.name)
    if args.npz:
        args.npz.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            args.npz,
            x=grid.x,
            y=grid.y,
            yaw=grid.yaw,
            score=scores,
            reachable=reachable,
            probability=probability,
            T_world_ee=T_world_ee,
            backend=np.array(backend.name),
        )
    summary = {
        "backend": backend.name,
        "ee": ee.tolist(),
        "png": str(args.png),
        "npz": str(args.npz) if args.npz else None,
        "slice_ms": slice_ms,
        "reachable_fraction": float(np.mean(reachable)),  # the backend's verdict, not score > 0
        "max_score": float(scores.max()),
        "best_poses_xy_yaw_score": top.tolist(),
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{backend.name}: {100 * summary['reachable_fraction']:.1f}% of base poses reach the EE, "
            f"best score {summary['max_score']:.3f}; wrote {args.png}"
            + (f" and {args.npz}" if args.npz else "")
        )
    return 0


def _plot(
    path: Path, scores: np.ndarray, grid: object, ee: np.ndarray, top: np.ndarray, backend_name: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    best = scores.max(axis=2)  # (nx, ny): best yaw per cell
    res = grid.resolution_m
    extent = (grid.x[0] - res / 2, grid.x[-1] + res / 2, grid.y[0] - res / 2, grid.y[-1] + res / 2)
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=120)
    im = ax.imshow(best.T, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=1.0, aspect="equal")
    fig.colorbar(im, ax=ax, label="score (best yaw per cell)")
    ax.plot(ee[0], ee[1], marker="*", color="red", markersize=14, label="EE position")
    if len(top):
        L = 0.12
        ax.quiver(
            top[:, 0],
            top[:, 1],
            L * np.cos(top[:, 2]),
            L * np.sin(top[:, 2]),
            color="white",
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.006,
            label=f"best {len(top)} base poses",
        )
        ax.plot(top[:, 0], top[:, 1], "o", color="white", markersize=4)
    ax.set_xlabel("base x [m] (world)")
    ax.set_ylabel("base y [m] (world)")
    ax.set_title(
        f"IRM ({backend_name}): EE at ({ee[0]:.2f}, {ee[1]:.2f}, {ee[2]:.2f}) m, "
        f"rpy ({ee[3]:.2f}, {ee[4]:.2f}, {ee[5]:.2f})",
        fontsize=9,
    )
    ax.legend(loc="upper right", fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# name -> function adding the sub-subcommand's parser (which sets `func`), or "module:function" for the
# ones imported only when used (train and eval import torch; switch must start fast)
SUBCOMMANDS: dict[str, Callable[[argparse._SubParsersAction], argparse.ArgumentParser] | str] = {
    "build": _add_build,
    "show": _add_show,
    "train": "services.commands.irm_learned:add_train_parser",
    "eval": "services.commands.irm_learned:add_eval_parser",
    "switch": "services.commands.irm_switch:add_switch_parser",
}


def _adder(entry: Callable | str) -> Callable[[argparse._SubParsersAction], argparse.ArgumentParser]:
    if callable(entry):
        return entry
    module, _, name = entry.partition(":")
    return getattr(importlib.import_module(module), name)


def add_parser(sub: argparse._SubParsersAction, only: str | None = None) -> argparse.ArgumentParser:
    """The `irm` parser; with `only` (a sub-subcommand's name), just that one (the CLI starts faster)."""
    parser = sub.add_parser("irm", help="the inverse reachability map: build, show, train, eval, switch")
    sub_irm = parser.add_subparsers(dest="irm_command", metavar="SUBCOMMAND", required=True)
    names = [only] if only in SUBCOMMANDS else list(SUBCOMMANDS)
    for name in names:
        _adder(SUBCOMMANDS[name])(sub_irm)
    return parser
