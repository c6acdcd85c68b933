"""The MPC's QPs solve to the same bits in every process (services/planning/proxsuite_build.py): ProxSuite's
plain build is the one loaded, and a seeded sequence of MPC-sized QPs through one kept ProxQpSolver gives
the same solutions in fresh processes whose heaps are laid out differently.

With ProxSuite's AVX2 or AVX512 build the same check fails: over ten paddings from 8 to 80 bytes, two
digests each appeared (measured with ProxSuite 0.8.0 on this machine, by forcing the build)."""

from __future__ import annotations

import subprocess
import sys

import proxsuite

from services.planning import qp as qpm
from services.planning.proxsuite_build import PLAIN_BUILD
from tests.conftest import ROOT

SEQUENCE = """
import ctypes, hashlib, sys
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
keep = libc.malloc(int(sys.argv[1]))  # moves where the solver's work memory lands
import numpy as np
from services.planning import qp as qpm
rng = np.random.default_rng(7)
solver = qpm.ProxQpSolver(1e-08, 0.0, 200, 1e-07)  # the MPC's settings
n, m = 40, 100  # the MPC's QP: 20 steps x (v, omega), 100 inequalities, a box
C = rng.standard_normal((m, n))
digest = hashlib.sha256()
for _ in range(30):
    L = rng.standard_normal((n, n)) * 0.3
    H = L @ L.T + np.diag(rng.uniform(0.5, 2.0, n))
    g = rng.standard_normal(n)
    z0 = rng.standard_normal(n) * 0.5
    l, u = C @ z0 - rng.uniform(0.05, 1.0, m), C @ z0 + rng.uniform(0.05, 1.0, m)
    box = np.full(n, 1.5)
    sol = solver.solve(qpm.QpProblem(H, g, np.zeros((0, n)), np.zeros(0), C, l, u, -box, box))
    assert sol.status == "solved", sol.status
    digest.update(sol.x.tobytes())
print(qpm.proxqp.__name__, digest.hexdigest())
"""


def test_the_plain_build_is_loaded():
    assert proxsuite._submodule.__name__ == PLAIN_BUILD
    assert qpm.proxqp.__name__ == f"{PLAIN_BUILD}.proxqp"


def test_a_qp_sequence_solves_to_the_same_bits_in_every_process():
    outs = set()
    for pad in (8, 24, 40, 56, 72, 88):
        out = subprocess.run(
            [sys.executable, "-c", SEQUENCE, str(pad)], cwd=ROOT, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr[-2000:]
        outs.add(out.stdout.strip())
    assert len(outs) == 1, outs
    assert next(iter(outs)).startswith(f"{PLAIN_BUILD}.proxqp ")
