"""The learned IRM's data and training: labels from the map, a split by voxel, seeds, checkpoints,
early stopping, and the `irmpc irm train` / `eval` commands on a tiny map."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from irm_model.dataset import (
    BOUNDARY,
    CENTRE_KINDS,
    FAR,
    KIND_NAMES,
    OUTSIDE,
    VOXEL,
    DatasetConfig,
    make_dataset,
    neighbour_cells,
)
from irm_model.errors import IrmError
from irm_model.grid import GridMap
from irm_model.learned import LearnedBackend, read_info
from irm_model.metrics import classification_metrics
from irm_model.network import NetConfig
from irm_model.sampling import build_grid
from irm_model.storage import save_grid
from irm_model.train import TrainConfig, train
from sim.robot import load_robot
from tests.maps import tiny_build_config

ROBOT = load_robot()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY_DATA = DatasetConfig(
    n_voxel=6000, n_near=3000, n_boundary=3000, n_boundary_near=1500, n_far=1500, n_outside=500, seed=3
)
TINY_NET = NetConfig(hidden=32, depth=2, n_freqs=2)


@pytest.fixture(scope="module")
def tiny_map() -> GridMap:
    cfg = tiny_build_config(300_000)
    return GridMap.from_build(build_grid(cfg, ROBOT), ROBOT.model_hash)


@pytest.fixture(scope="module")
def dataset(tiny_map):
    return make_dataset(tiny_map, TINY_DATA)


def test_examples_are_labelled_by_the_map_and_split_by_voxel(tiny_map, dataset):
    parts = (dataset.train, dataset.val, dataset.test)
    groups = [set(p.group.tolist()) for p in parts]
    assert not (groups[0] & groups[1]) and not (groups[0] & groups[2]) and not (groups[1] & groups[2])
    n = sum(len(p) for p in parts)
    assert 0.05 < len(dataset.test) / n < 0.15 and 0.05 < len(dataset.val) / n < 0.15
    for p in parts:
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = p.R_armbase_ee, p.p_armbase_ee_m
        np.testing.assert_allclose(tiny_map.score_armbase(T), p.score, atol=2e-3)  # float32 poses
        assert np.array_equal(p.reachable, p.score > 0)
    counts = dataset.train.counts()
    assert set(counts) == set(KIND_NAMES)
    # boundary and far voxel centres, and poses outside the lattice, are unreachable by construction
    for kind in (BOUNDARY, FAR, OUTSIDE):
        assert counts[KIND_NAMES[kind]]["reachable"] == 0
    assert counts["voxel"]["reachable"] > 0.7 * counts["voxel"]["n"]  # a few centres fall outside the extent
    centres = dataset.test.centres()
    assert set(np.unique(centres.kind)) <= set(CENTRE_KINDS) and VOXEL in centres.kind
    # one example per voxel centre
    c = np.isin(dataset.train.kind, CENTRE_KINDS)
    assert len(np.unique(dataset.train.group[c])) == c.sum()


def test_the_dataset_is_seeded(tiny_map, dataset):
    again = make_dataset(tiny_map, TINY_DATA)
    np.testing.assert_array_equal(again.train.p_armbase_ee_m, dataset.train.p_armbase_ee_m)
    np.testing.assert_array_equal(again.test.group, dataset.test.group)
    other = make_dataset(tiny_map, DatasetConfig(**{**TINY_DATA.to_dict(), "seed": 4}))
    assert not np.array_equal(other.test.group[:100], dataset.test.group[:100])


def test_neighbour_cells_are_one_bin_away(tiny_map):
    spec = tiny_map.spec
    n, no = spec.orientation_bins_per_axis, spec.n_orientations
    ir, iz, face, b = 3, 5, 2, (1, 2, 1)
    io = ((face * n + b[0]) * n + b[1]) * n + b[2]
    cell = (ir * spec.nz + iz) * no + io
    nb = neighbour_cells(spec, np.array([cell]))[0]
    assert len(set(nb.tolist())) == 10 and np.all(nb >= 0)
    decoded = {(c // (no * spec.nz), (c // no) % spec.nz, c % no) for c in nb.tolist()}
    assert (ir - 1, iz, io) in decoded and (ir, iz + 1, io) in decoded and (ir, iz, io + 1) in decoded
    edge = neighbour_cells(spec, np.array([(0 * spec.nz + 0) * no + 0]))[0]
    assert (edge == -1).sum() == 5  # r-1, z-1 and the three orientation axes' -1 leave the lattice


def test_classification_metrics():
    m = classification_metrics(np.array([1, 1, 0, 0, 1], bool), np.array([1, 0, 0, 1, 1], bool))
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3) and m["accuracy"] == pytest.approx(3 / 5)


def quick(**kw) -> TrainConfig:
    base = dict(epochs=6, batch_size=256, progress=False, threads=1, time_budget_s=0, seed=5, calib_ik_n=0)
    return TrainConfig(**{**base, **kw})


def test_training_learns_and_is_reproducible(tiny_map, dataset, tmp_path):
    a = train(
        dataset, TINY_NET, quick(calib_ik_n=12), robot_hash=ROBOT.model_hash, out=tmp_path / "a.safetensors"
    )
    b = train(dataset, TINY_NET, quick(), robot_hash=ROBOT.model_hash)
    for k, v in a.net.state_dict().items():
        assert torch.equal(v, b.net.state_dict()[k]), k
    test = a.metrics["test"]
    frac = dataset.test.centres().reachable.mean()
    assert test["accuracy"] > max(frac, 1 - frac) + 0.05  # better than always saying the majority class
    assert test["f1"] > 2 * frac / (1 + frac)  # better than saying "reachable" everywhere
    assert a.stopped == "max_epochs" and len(a.history) == 6
    # the weights file says what it was trained on and how well it does
    info = read_info(tmp_path / "a.safetensors")
    assert info.robot_hash == ROBOT.model_hash
    assert info.train_config["data"] == TINY_DATA.to_dict() and info.train_config["train"]["seed"] == 5
    assert info.metrics["test"]["f1"] == pytest.approx(test["f1"])
    assert info.net_config.ref_point_ee_m == tuple(tiny_map.spec.ref_point_ee_m)
    be = LearnedBackend(tmp_path / "a.safetensors")
    assert be.net.config == info.net_config
    # the threshold: calibrated on 3 x 12 IK pairs of seed 1e6 + 5, stored, used by the test metrics
    cal = a.calibration
    assert cal["n"] == 36 and cal["seed"] == 1_000_005 and cal["tau"] == a.reach_threshold
    assert cal["agreement_at_tau"] >= cal["agreement_at_half"] and cal["min_val_f1"] == 0.97
    assert set(cal["by_protocol"]) == {"random_base", "near_boundary"}
    assert info.threshold_calibrated and info.reach_threshold == a.reach_threshold == be.reach_threshold
    assert (
        info.calibration["tau"] == a.reach_threshold and info.metrics["reach_threshold"] == a.reach_threshold
    )
    assert test["threshold"] == a.reach_threshold
    assert b.calibration == {} and b.reach_threshold == 0.5 and b.metrics["test"]["threshold"] == 0.5


def test_checkpoints_resume_and_early_stopping(dataset, tmp_path):
    ck = tmp_path / "ck"
    first = train(dataset, TINY_NET, quick(epochs=2), robot_hash=ROBOT.model_hash, checkpoint_dir=ck)
    assert (ck / "last.pt").is_file() and (ck / "best.pt").is_file()
    more = train(
        dataset, TINY_NET, quick(epochs=4), robot_hash=ROBOT.model_hash, checkpoint_dir=ck, resume=True
    )
    assert [h["epoch"] for h in more.history] == [1, 2, 3, 4]
    assert more.history[:2] == first.history
    with pytest.raises(IrmError, match="another net"):
        train(
            dataset,
            NetConfig(hidden=8, depth=1),
            quick(),
            robot_hash=ROBOT.model_hash,
            checkpoint_dir=ck,
            resume=True,
        )
    # a learning rate too small to improve anything: stops after `patience` epochs without progress
    stuck = train(dataset, TINY_NET, quick(epochs=20, lr=1e-12, patience=2), robot_hash=ROBOT.model_hash)
    assert stuck.stopped == "early_stop" and len(stuck.history) == 3
    budget = train(dataset, TINY_NET, quick(epochs=20, time_budget_s=1e-3), robot_hash=ROBOT.model_hash)
    assert budget.stopped == "time_budget" and len(budget.history) == 1


def test_cuda_refused_clearly_where_there_is_none(dataset):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: see test_training_on_cuda")
    with pytest.raises(IrmError, match="CUDA"):
        train(dataset, TINY_NET, quick(device="cuda"), robot_hash=ROBOT.model_hash)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_training_on_cuda(dataset, tmp_path):
    res = train(
        dataset, TINY_NET, quick(device="cuda"), robot_hash=ROBOT.model_hash, out=tmp_path / "g.safetensors"
    )
    assert res.metrics["test"]["n"] > 0
    cpu = LearnedBackend(tmp_path / "g.safetensors")
    gpu = LearnedBackend(tmp_path / "g.safetensors", device="cuda")
    T = np.eye(4)
    T[:3, 3] = (0.7, 0.1, 0.8)
    np.testing.assert_allclose(gpu.score(T, np.zeros(3)), cpu.score(T, np.zeros(3)), atol=1e-5)


def irmpc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_train_and_eval_commands(tiny_map, tmp_path):
    grid_file = save_grid(tiny_map, tmp_path / "grid.npz")
    weights = tmp_path / "learned.safetensors"
    out = irmpc(
        "irm", "train", "--map", str(grid_file), "--out", str(weights), "--data-scale", "0.02",
        "--hidden", "16", "--depth", "1", "--epochs", "2", "--threads", "1", "--no-progress", "--json",
        "--calib-ik-pairs", "10", "--calib-min-val-f1", "0",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert {
        "f1",
        "score_mae",
        "file_bytes",
        "train_time_s",
        "size_ratio",
        "stopped",
        "reach_threshold",
    } <= set(res)
    assert res["calibration"]["n"] == 30 and res["calibration"]["min_val_f1"] == 0
    assert (
        res["file_bytes"] == weights.stat().st_size
        and (tmp_path / "learned.safetensors.ckpt" / "last.pt").is_file()
    )
    out = irmpc(
        "irm",
        "eval",
        "--map",
        str(grid_file),
        "--weights",
        str(weights),
        "--ik-pairs",
        "40",
        "--no-speed",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    ev = json.loads(out.stdout)
    assert 0 <= ev["f1"] <= 1 and ev["score_mae"] >= 0
    assert ev["f1"] == pytest.approx(res["f1"])  # the same held-out voxels, drawn again from the map
    assert ev["learned_threshold"] == res["reach_threshold"] and ev["learned_threshold_calibrated"]
    assert ev["calibration"]["seed"] == 1_000_000 and ev["notes"] == []
    ik = ev["ik_agreement"]
    assert ik["n"] == 80 and 0 <= ik["learned"] <= 1 and 0 <= ik["grid"] <= 1  # 40 bases x 2 EE poses
    assert ev["size"]["grid_file_bytes"] == grid_file.stat().st_size
    # bad input: a clear message, exit code 2, no traceback
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"garbage")
    out = irmpc("irm", "eval", "--map", str(grid_file), "--weights", str(bad), "--no-speed")
    assert out.returncode == 2 and "corrupt" in out.stderr and "Traceback" not in out.stderr
    out = irmpc("irm", "train", "--map", str(tmp_path / "none.npz"), "--out", str(weights))
    assert out.returncode == 2 and "irmpc irm build" in out.stderr
