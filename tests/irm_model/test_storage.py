"""The map file: round trip, metadata, refusals naming what differs."""

import json
import math

import numpy as np
import pytest

from irm_model.errors import IrmError
from irm_model.grid import GridBackend
from irm_model.storage import FORMAT_VERSION, load_grid, read_meta


def test_round_trip_keeps_arrays_and_metadata(small_map, small_map_file, robot):
    m = load_grid(small_map_file, robot.model_hash)
    np.testing.assert_array_equal(m.cells, small_map.cells)
    np.testing.assert_array_equal(m.score, small_map.score)
    np.testing.assert_array_equal(m.count, small_map.count)
    np.testing.assert_array_equal(m.extent, small_map.extent)
    assert m.spec == small_map.spec and m.manip_max == small_map.manip_max
    meta = read_meta(small_map_file)
    assert meta["format_version"] == FORMAT_VERSION and meta["robot_hash"] == robot.model_hash
    assert meta["samples"] == 300_000 and meta["seed"] == 1
    assert meta["spec"]["position_res_m"] == 0.05 and meta["build_time_s"] > 0
    assert "Vahrenkamp" in meta["normalization"]


def test_loaded_backend_scores_like_the_built_one(small_map, small_map_file, small_backend):
    loaded = GridBackend.from_file(small_map_file)
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = [0.8, 0.1, 0.6]
    b = np.column_stack((rng.uniform(-0.5, 2, 2000), rng.uniform(-1, 1, 2000), rng.uniform(-3, 3, 2000)))
    np.testing.assert_array_equal(loaded.score(T, b), small_backend.score(T, b))


def _rewrite(src, dst, **changes):
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"][()]))
    meta.update(changes)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(dst, **arrays)
    return dst


def test_other_robot_version_or_resolution_is_refused(small_map_file, robot, tmp_path):
    other = _rewrite(small_map_file, tmp_path / "other.npz", robot_hash="feedfacefeedface")
    with pytest.raises(IrmError, match=r"robot model feedfacefeedface.*expected " + robot.model_hash):
        load_grid(other, robot.model_hash)
    with pytest.raises(IrmError, match="robot model"):
        GridBackend.from_file(other)
    old = _rewrite(small_map_file, tmp_path / "old.npz", format_version=FORMAT_VERSION + 1)
    with pytest.raises(IrmError, match=f"format version {FORMAT_VERSION + 1}"):
        load_grid(old, robot.model_hash)
    with pytest.raises(IrmError, match=r"position resolution 0.05 m \(expected 0.1 m\)"):
        load_grid(small_map_file, robot.model_hash, position_res_m=0.1)
    with pytest.raises(IrmError, match="orientation resolution"):
        load_grid(small_map_file, robot.model_hash, angle_res_rad=math.pi / 16)
    with pytest.raises(IrmError, match="azimuth bins"):
        load_grid(small_map_file, robot.model_hash, azimuth_bins=32)
    # the matching expectations load
    load_grid(
        small_map_file, robot.model_hash, position_res_m=0.05, angle_res_rad=math.pi / 8, azimuth_bins=64
    )


def test_missing_or_foreign_files_are_refused(tmp_path):
    with pytest.raises(IrmError, match="irmpc irm build"):
        load_grid(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(IrmError, match="not an IRM map"):
        load_grid(junk)
    np.savez(tmp_path / "foreign.npz", meta=np.array(json.dumps({"format": "something else"})))
    with pytest.raises(IrmError, match="not an IRM map"):
        load_grid(tmp_path / "foreign.npz")
