"""sim/mj_native.py: each C function called from a numba kernel gives what its Python binding gives, to the
bit, on the Panda-Scout model at random states."""

from __future__ import annotations

import mujoco
import numpy as np
from numba import njit

from sim import mj_native as mjn
from sim.model import build_model


@njit(cache=True)
def _pipeline(ma: int, da: int, rne: np.ndarray, jacp: np.ndarray, jacr: np.ndarray, site: int) -> None:
    m, d = mjn.ptr(ma), mjn.ptr(da)
    mjn.mj_kinematics(m, d)
    mjn.mj_comPos(m, d)
    mjn.mj_crb(m, d)
    mjn.mj_comVel(m, d)
    mjn.mj_rne(m, d, 0, mjn.ptr(rne.ctypes.data))
    mjn.mj_jacSite(m, d, mjn.ptr(jacp.ctypes.data), mjn.ptr(jacr.ctypes.data), site)


@njit(cache=True)
def _dense(
    m: int, d: int, full: np.ndarray, res: np.ndarray, vec: np.ndarray, body: int, jp: np.ndarray
) -> None:
    mjn.mj_fullM(m, d, full.ctypes)
    mjn.mj_mulM(m, d, res.ctypes, vec.ctypes)
    mjn.mj_jacBody(m, d, jp.ctypes, jp[3:].ctypes, body)


@njit(cache=True)
def _steps(ma: int, da: int, n: int) -> None:
    m, d = mjn.ptr(ma), mjn.ptr(da)
    for _ in range(n):
        mjn.mj_step2(m, d)
        mjn.mj_step1(m, d)


def test_native_calls_equal_the_bindings_to_the_bit():
    model = build_model()
    rng = np.random.default_rng(0)
    site = model.nsite - 1
    body = model.nbody - 1
    for _ in range(5):
        d_py, d_nb = mujoco.MjData(model), mujoco.MjData(model)
        qpos = model.qpos0 + 0.3 * rng.standard_normal(model.nq)
        qvel = rng.standard_normal(model.nv)
        for d in (d_py, d_nb):
            d.qpos[:], d.qvel[:] = qpos, qvel
        rne_py, rne_nb = np.zeros(model.nv), np.zeros(model.nv)
        jp_py, jr_py = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        jp_nb, jr_nb = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_kinematics(model, d_py)
        mujoco.mj_comPos(model, d_py)
        mujoco.mj_crb(model, d_py)
        mujoco.mj_comVel(model, d_py)
        mujoco.mj_rne(model, d_py, 0, rne_py)
        mujoco.mj_jacSite(model, d_py, jp_py, jr_py, site)
        _pipeline(model._address, d_nb._address, rne_nb, jp_nb, jr_nb, site)
        assert rne_py.tobytes() == rne_nb.tobytes() and rne_py.any()
        assert jp_py.tobytes() == jp_nb.tobytes() and jr_py.tobytes() == jr_nb.tobytes() and jp_py.any()
        assert d_py.xpos.tobytes() == d_nb.xpos.tobytes()

        full_py, full_nb = np.zeros((model.nv, model.nv)), np.zeros((model.nv, model.nv))
        vec = rng.standard_normal(model.nv)
        res_py, res_nb = np.zeros(model.nv), np.zeros(model.nv)
        jb_py, jb_nb = np.zeros((6, model.nv)), np.zeros((6, model.nv))
        mujoco.mj_fullM(model, d_py, full_py)
        mujoco.mj_mulM(model, d_py, res_py, vec)
        mujoco.mj_jacBody(model, d_py, jb_py[:3], jb_py[3:], body)
        _dense(model._address, d_nb._address, full_nb, res_nb, vec, body, jb_nb)
        assert full_py.tobytes() == full_nb.tobytes() and full_py.any()
        assert res_py.tobytes() == res_nb.tobytes() and jb_py.tobytes() == jb_nb.tobytes()


def test_native_steps_equal_the_bindings_to_the_bit():
    model = build_model()
    d_py, d_nb = mujoco.MjData(model), mujoco.MjData(model)
    for d in (d_py, d_nb):
        d.qpos[:] = model.qpos0
        d.ctrl[:] = 0.1
        mujoco.mj_step1(model, d)
    for _ in range(200):
        mujoco.mj_step2(model, d_py)
        mujoco.mj_step1(model, d_py)
    _steps(model._address, d_nb._address, 200)
    assert d_py.qpos.tobytes() == d_nb.qpos.tobytes() and d_py.time == d_nb.time > 0
    assert not np.array_equal(d_py.qpos, model.qpos0)  # it moved


@njit(cache=True)
def _mat2quat(quat: np.ndarray, mat: np.ndarray) -> None:
    mjn.mju_mat2Quat(quat.ctypes, mat.ctypes)


def test_native_mat2quat_equals_the_binding_to_the_bit():
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = rng.standard_normal(4)
        mat = np.empty(9)
        mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
        want, got = np.empty(4), np.empty(4)
        mujoco.mju_mat2Quat(want, mat)
        _mat2quat(got, mat)
        assert got.tobytes() == want.tobytes()
