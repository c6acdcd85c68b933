"""The learned IRM's calibrated decision threshold τ: the choice (a pure function on synthetic figures),
its round trip through the weights file, old files without one, and the verdict that uses it."""

import json

import numpy as np
import pytest
import torch

from irm_model.calibrate import (
    CALIB_SEED_OFFSET,
    THRESHOLD_GRID,
    calibration_pairs,
    calibration_seed,
    choose_threshold,
)
from irm_model.errors import IrmError
from irm_model.evaluate import IK_RNG_SEED, says_reachable, threshold_notes
from irm_model.learned import LearnedBackend, read_info, save_weights
from irm_model.network import IrmNet, NetConfig
from sim.robot import load_robot
from tests.irm_model.test_learned import random_pairs

ROBOT = load_robot()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- the choice: a pure function ------------------------------------------------------------------
def test_the_grid_is_005_to_095_and_holds_half():
    assert THRESHOLD_GRID[0] == 0.05 and THRESHOLD_GRID[-1] == 0.95 and 0.5 in THRESHOLD_GRID
    assert len(THRESHOLD_GRID) == 19


def test_picks_the_threshold_that_agrees_best():
    rng = np.random.default_rng(0)
    prob = rng.uniform(0, 1, 20_000)
    truth = prob > 0.72  # an over-confident net: the truth says "reachable" only above 0.72
    c = choose_threshold(prob, truth)
    assert c.tau == pytest.approx(0.7)  # the grid value closest to 0.72
    assert c.n == 20_000
    assert c.agreement_at_tau == pytest.approx(np.mean((prob > 0.7) == truth))
    assert c.agreement_at_half == pytest.approx(np.mean((prob > 0.5) == truth))
    assert c.agreement_at_tau > c.agreement_at_half + 0.15
    assert c.unconstrained_tau == c.tau and c.val_f1_curve == ()
    assert len(c.agreement_curve) == len(c.grid) and max(c.agreement_curve) == c.agreement_at_tau
    # an under-confident one goes the other way
    assert choose_threshold(prob, prob > 0.21).tau == pytest.approx(0.2)


def test_ties_go_to_the_threshold_closest_to_half():
    # a confident net: every grid value gives the same agreement -> 0.5 stays
    prob = np.array([0.01, 0.02, 0.98, 0.99, 0.97])
    truth = np.array([False, True, True, True, False])
    c = choose_threshold(prob, truth)
    assert c.tau == 0.5 and c.agreement_at_tau == c.agreement_at_half == pytest.approx(0.6)
    # 0.5 does worse than its neighbours, which tie with each other and with farther values: the nearer
    # ones win, and of 0.45 and 0.55 (as near) the lower
    c = choose_threshold(np.array([0.48, 0.52]), np.array([True, False]))
    assert c.agreement_at_half == 0.0 and c.tau == 0.45 and c.agreement_at_tau == 0.5


def test_the_validation_f1_floor_keeps_tau_where_f1_holds():
    rng = np.random.default_rng(1)
    prob = rng.uniform(0, 1, 5000)
    truth = prob > 0.88  # IK's best: 0.9 (0.85 and 0.9 would be about as good; 0.9 is nearer 0.88)
    val_prob = rng.uniform(0, 1, 5000)
    val_truth = val_prob > 0.5  # the map's labels agree with the net at 0.5: F1 falls as τ rises
    free = choose_threshold(prob, truth)
    assert free.tau == pytest.approx(0.9)
    c = choose_threshold(prob, truth, val_prob=val_prob, val_truth=val_truth, min_val_f1=0.9)
    assert c.unconstrained_tau == pytest.approx(0.9)
    assert c.tau < 0.9 and c.val_f1_at_tau >= 0.9
    nxt = c.grid.index(c.tau) + 1
    assert c.val_f1_curve[nxt] < 0.9  # the next τ up breaks the floor: τ is the highest that holds it
    # 0.5 always competes, even when it misses the floor itself
    c = choose_threshold(prob, truth, val_prob=val_prob, val_truth=~val_truth, min_val_f1=0.99)
    assert c.tau == 0.5
    with pytest.raises(IrmError, match="val_prob"):
        choose_threshold(prob, truth, min_val_f1=0.9)


def test_bad_input_is_refused():
    with pytest.raises(IrmError, match="shape"):
        choose_threshold(np.zeros(3), np.zeros(4, bool))
    with pytest.raises(IrmError, match="no calibration pairs"):
        choose_threshold(np.zeros(0), np.zeros(0, bool))
    with pytest.raises(IrmError, match="hold 0.5"):
        choose_threshold(np.zeros(3), np.zeros(3, bool), grid=(0.3, 0.7))
    with pytest.raises(IrmError, match="finite"):
        choose_threshold(np.array([0.1, np.nan]), np.zeros(2, bool))


def test_the_calibration_seed_is_never_an_eval_default():
    for s in (0, 1, 5, 123):
        c = calibration_seed(s)
        assert c == CALIB_SEED_OFFSET + s and c not in (0, 5, IK_RNG_SEED)
    with pytest.raises(IrmError):
        calibration_seed(-1)


def test_calibration_pairs_are_not_the_eval_pairs():
    from irm_model.evaluate import ik_pairs, ik_pairs_near_boundary

    cal = calibration_pairs(calibration_seed(0), n=8, robot=ROBOT)
    assert len(cal.ik_reachable) == 3 * 8 and set(cal.case) == {"down", "forward", "near_boundary"}
    ev, hard = ik_pairs(8, robot=ROBOT), ik_pairs_near_boundary(8, seed=0, robot=ROBOT)
    assert not np.isin(cal.base_xy_yaw[:16, 0], ev.base_xy_yaw[:, 0]).any()
    assert not np.isin(cal.base_xy_yaw[16:, 0], hard.base_xy_yaw[:, 0]).any()


# --- the weights file and the verdict ---------------------------------------------------------------
@pytest.fixture(scope="module")
def net() -> IrmNet:
    torch.manual_seed(3)
    n = IrmNet(NetConfig(hidden=16, depth=1, n_freqs=2))
    with torch.no_grad():
        n.mlp[-1].weight.mul_(8.0)  # spread P(reachable) over [0, 1]
    return n.eval()


def _pairs(K: int = 400) -> tuple[np.ndarray, np.ndarray]:
    return random_pairs(np.random.default_rng(7), K)


def test_threshold_round_trips_through_the_weights_file(net, tmp_path):
    path = tmp_path / "w.safetensors"
    cal = {"tau": 0.7, "n": 3000, "agreement_at_half": 0.98, "agreement_at_tau": 0.99, "seed": 1_000_000}
    save_weights(net, path, robot_hash=ROBOT.model_hash, reach_threshold=0.7, calibration=cal)
    info = read_info(path)
    assert info.reach_threshold == 0.7 and info.threshold_calibrated and info.calibration == cal
    be = LearnedBackend(path)
    assert be.reach_threshold == 0.7 and threshold_notes(be, seed=0) == []
    assert any("calibration seed" in n for n in threshold_notes(be, seed=1_000_000))
    # an out-of-range τ in the metadata is refused
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    for bad in ("1.5", "0", "nan", "x"):
        save_file(tensors, str(tmp_path / "bad.safetensors"), metadata={**meta, "reach_threshold": bad})
        with pytest.raises(IrmError, match="reach_threshold"):
            read_info(tmp_path / "bad.safetensors")
    with pytest.raises(IrmError):
        save_weights(net, tmp_path / "x.safetensors", robot_hash=ROBOT.model_hash, reach_threshold=1.0)


def test_old_files_without_a_threshold_load_with_half(net, tmp_path):
    path = tmp_path / "old.safetensors"
    save_weights(net, path, robot_hash=ROBOT.model_hash, metrics={"test": {"f1": 0.9}})
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    assert "reach_threshold" not in meta and "calibration" not in meta  # what a pre-calibration file holds
    info = read_info(path)
    assert info.reach_threshold == 0.5 and not info.threshold_calibrated and info.calibration == {}
    be = LearnedBackend(path)
    assert be.reach_threshold == 0.5
    notes = threshold_notes(be, seed=0)
    assert len(notes) == 1 and "no calibrated reach_threshold" in notes[0] and "0.5" in notes[0]
    mem = LearnedBackend(net, robot=ROBOT)
    assert mem.reach_threshold == 0.5 and not mem.threshold_given  # a net in memory: 0.5 too
    given = LearnedBackend(path, reach_threshold=0.9)
    assert given.threshold_given and "threshold given, P > 0.9" in threshold_notes(given, seed=0)[0]


def test_says_reachable_uses_the_threshold(net, tmp_path):
    T, b = _pairs()
    path = tmp_path / "w.safetensors"
    save_weights(net, path, robot_hash=ROBOT.model_hash, reach_threshold=0.8, calibration={"n": 1})
    be = LearnedBackend(path)
    p = be.reach_probability(T, b)
    assert np.sum((p > 0.5) & (p <= 0.8)) >= 10  # enough pairs between 0.5 and 0.8: the test can fail
    v = be.says_reachable(T, b)
    np.testing.assert_array_equal(v, p > 0.8)
    assert not np.array_equal(v, p > 0.5)
    np.testing.assert_array_equal(says_reachable(be, T, b), v)  # the eval's verdict is the backend's
    from irm_model.backend import load_backend

    loaded = load_backend("learned", path, robot=ROBOT)  # what `irmpc irm show --backend learned` uses
    assert loaded.reach_threshold == 0.8
    np.testing.assert_array_equal(loaded.says_reachable(T, b), v)
    low = LearnedBackend(path, reach_threshold=0.2)  # an explicit τ overrides the file's
    assert low.reach_threshold == 0.2
    np.testing.assert_array_equal(low.says_reachable(T, b), p > 0.2)
    # the score (what the MPC uses) does not depend on τ
    np.testing.assert_array_equal(low.score(T, b), be.score(T, b))


def test_eval_reports_the_threshold(net, tmp_path):
    """irm_model.evaluate.ik_agreement and held-out F1 use τ (a fake IK set: labels from P itself)."""
    from irm_model.evaluate import IkPairs, ik_agreement

    T, b = _pairs()
    path = tmp_path / "w.safetensors"
    save_weights(net, path, robot_hash=ROBOT.model_hash, reach_threshold=0.8, calibration={"n": 1})
    be = LearnedBackend(path)
    p = be.reach_probability(T, b)
    pairs = IkPairs(T, b, p > 0.8, np.full(len(p), "x"))
    at_half = LearnedBackend(net, robot=ROBOT, reach_threshold=0.5)
    out = ik_agreement({"learned": be, "learned_at_half": at_half}, pairs)
    assert out["learned"] == 1.0 and out["learned_at_half"] == pytest.approx(np.mean((p > 0.5) == (p > 0.8)))
    assert out["learned_at_half"] < 1.0
    json.dumps(out)
