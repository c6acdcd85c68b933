"""The map file: one compressed .npz, versioned, sparse over the occupied cells, with JSON metadata.

Arrays: `cells` (N,) int32 occupied cell ids; `score` (N, azimuth_bins) float16; `count` (N,) uint32
(saturating); `extent` (N, 4) uint8 the samples' (r, z) extent within each cell; `meta` a 0-d unicode array holding the JSON metadata: format name and version, robot model
hash, the VoxelSpec (resolutions and bounds), sample count, seed, build time, normalization, ...
A file of another format version, robot model or resolution is refused with an IrmError saying which.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from irm_model.errors import IrmError
from irm_model.grid_map import GridMap, map_robot_label, robot_label
from irm_model.voxel import VoxelSpec

FORMAT_NAME = "irmpc-irm-grid"
FORMAT_VERSION = 1
NORMALIZATION = "per-voxel best Yoshikawa manipulability / map maximum (Vahrenkamp et al. 2013)"


def save_grid(grid_map: GridMap, path: str | Path) -> Path:
    """Write the map atomically (a temporary file, then rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(grid_map.meta)
    meta.update(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        robot_hash=grid_map.robot_hash,
        spec=grid_map.spec.to_dict(),
        manip_max=grid_map.manip_max,
        normalization=NORMALIZATION,
        n_cells_occupied=len(grid_map.cells),
    )
    if len(grid_map.cells) and grid_map.cells.max() >= 2**31:
        raise IrmError(f"{len(grid_map.cells)} cells do not fit the file's int32 ids; coarsen the lattice")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez_compressed(
            tmp,
            meta=np.array(json.dumps(meta)),
            cells=grid_map.cells.astype(np.int32),
            score=grid_map.score.astype(np.float16),
            count=np.minimum(grid_map.count, 2**32 - 1).astype(np.uint32),
            extent=grid_map.extent,
        )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_meta(path: str | Path) -> dict:
    """The file's metadata only (cheap); raises IrmError when it is no map file of ours."""
    path = Path(path)
    if not path.is_file():
        raise IrmError(f"no IRM map at {path}; build one with `irmpc irm build --out {path}`")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"][()]))
    except (OSError, ValueError, KeyError) as exc:
        raise IrmError(f"{path} is not an IRM map file ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != FORMAT_NAME:
        raise IrmError(
            f"{path} is not an IRM map file (format {meta.get('format')!r}, expected {FORMAT_NAME})"
        )
    return meta


def load_grid(
    path: str | Path,
    robot_hash: str | None = None,
    position_res_m: float | None = None,
    angle_res_rad: float | None = None,
    azimuth_bins: int | None = None,
    robot: object | None = None,
) -> GridMap:
    """Load a map, refusing another format version, robot model (hash) or the resolutions asked for.

    `robot` (a sim.robot.Robot): expect its model hash, and name it when the map is another robot's."""
    path = Path(path)
    meta = read_meta(path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise IrmError(
            f"{path}: map format version {meta.get('format_version')}, this code reads version "
            f"{FORMAT_VERSION}; rebuild it with `irmpc irm build`"
        )
    if robot is not None:
        robot_hash = robot_hash or robot.model_hash
    if robot_hash is not None and meta.get("robot_hash") != robot_hash:
        asked = robot_label(robot) if robot is not None else robot_hash
        rebuild = f" --robot {robot.name}" if robot is not None else ""
        raise IrmError(
            f"{path}: map built for robot model {map_robot_label(meta)}, expected {asked}; "
            f"rebuild it with `irmpc irm build{rebuild}`"
        )
    spec = VoxelSpec.from_dict(meta["spec"])
    wrong = []
    if position_res_m is not None and not math.isclose(spec.position_res_m, position_res_m, rel_tol=1e-6):
        wrong.append(f"position resolution {spec.position_res_m} m (expected {position_res_m} m)")
    if angle_res_rad is not None:
        n = max(1, int(round(math.pi / angle_res_rad)))
        if n != spec.orientation_bins_per_axis:
            wrong.append(
                f"orientation resolution π/{spec.orientation_bins_per_axis} rad (expected π/{n} rad)"
            )
    if azimuth_bins is not None and azimuth_bins != spec.azimuth_bins:
        wrong.append(f"{spec.azimuth_bins} azimuth bins (expected {azimuth_bins})")
    if wrong:
        raise IrmError(f"{path}: map resolution differs: {'; '.join(wrong)}")
    with np.load(path, allow_pickle=False) as z:
        cells, score, count = z["cells"].astype(np.int64), z["score"], z["count"].astype(np.int64)
        extent = z["extent"]
    meta["file_bytes"] = path.stat().st_size
    return GridMap(spec, meta["robot_hash"], cells, score, count, meta["manip_max"], extent, meta)
