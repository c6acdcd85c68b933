"""IRM figures: build samples/s, slice time, batch score throughput, file size and load time per backend.

Sections: `build` (a short build of --build-samples, throughput after the first chunk, voxelization
included; compile time apart) and one per backend in `BACKEND_SECTIONS` (grid and learned, side by side; the learned one is
one more entry). A backend section loads its default file (or --map for the grid; the map this bench
just built when none exists) and reports:
* `slice_ms`: median time of one EE pose's slice over 3 m × 3 m × 16 yaws at 5 cm (57 600 base poses);
* `queries_per_s`: `score` on a batch of --queries random (EE pose, base pose) pairs;
* `grad_queries_per_s`: the same with `score_and_grad`;
* `file_bytes`, `load_s` (median of 3 loads).

`--robot NAME|FILE` times that robot (default the Panda on the Scout), reported as `robot`: the build
samples its arm, and the grid section loads its map (`irmpc irm build --robot R` writes it; else the map
this bench just built), the learned section its network (`irmpc irm train --robot R`; else the section
holds the error).
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

from services.bench import add_robot_argument, bench_robot
from services.bench.backend_figures import backend_figures
from services.bench.irm_learned import bench_section


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_argument(parser)
    parser.add_argument(
        "--map",
        type=Path,
        default=None,
        help="grid map to time (default: the robot's built one, `irmpc irm build [--robot R]`)",
    )
    parser.add_argument(
        "--build-samples", type=float, default=3e6, help="samples of the timed build (default 3e6)"
    )
    parser.add_argument("--no-compile", action="store_true", help="time the build eager")
    parser.add_argument("--repeats", type=int, default=30, help="slices to time (default 30)")
    parser.add_argument("--queries", type=int, default=100_000, help="pairs per batch score (default 1e5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, help="torch CPU threads for the build (default: torch's)")


def _bench_build(args: argparse.Namespace, ctx: dict) -> dict:
    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid

    robot = ctx["robot"]
    config = BuildConfig(
        samples=int(args.build_samples),
        seed=args.seed,
        compile=not args.no_compile,
        progress=False,
        threads=args.threads,
    )
    result = build_grid(config, robot)
    ctx["built"] = GridMap.from_build(result, robot.model_hash)
    return {
        "samples": result.samples,
        "samples_per_s": result.samples_per_s,
        "first_chunk_s": result.compile_time_s,
        "build_time_s": result.build_time_s,
        "compiled": result.compiled,
        "device": result.device,
    }


def _bench_grid(args: argparse.Namespace, ctx: dict) -> dict:
    from irm_model.grid import GridBackend
    from irm_model.storage import save_grid

    path, source = ctx["map"], "file"
    robot = ctx["robot_arg"]
    tmp = None
    if not path.is_file():
        tmp = tempfile.TemporaryDirectory()
        path, source = save_grid(ctx["built"], Path(tmp.name) / "grid.npz"), "this bench's build"
    try:
        figures = backend_figures(lambda: GridBackend.from_file(path, robot), path, args)
        m = GridBackend.from_file(path, robot).map
        figures.update(
            map_source=source,
            map_samples=m.meta.get("samples"),
            occupied_cells=len(m.cells),
            occupied_voxels=m.n_occupied_voxels,
        )
        return figures
    finally:
        if tmp is not None:
            tmp.cleanup()


# section name -> function(args, shared context) -> figures; a learned-backend section is one more entry
BACKEND_SECTIONS: dict[str, Callable[[argparse.Namespace, dict], dict]] = {
    "grid": _bench_grid,
    "learned": bench_section,
}


def run(args: argparse.Namespace) -> dict:
    from irm_model.grid import default_map_path

    robot = bench_robot(args)
    # ctx["robot_arg"]: what the sections load files for, None for the default robot so that the loads time
    # what they did before --robot (from_file then loads the default robot itself); ctx["map"]: --map, else
    # the robot's built map
    given = getattr(args, "robot", None) is not None
    ctx: dict = {
        "robot": robot,
        "robot_arg": robot if given else None,
        "map": Path(args.map or default_map_path(robot)),
    }
    out = {"build": _bench_build(args, ctx)}
    for name, section in BACKEND_SECTIONS.items():
        out[name] = section(args, ctx)
    out["robot"] = robot.name
    return out
