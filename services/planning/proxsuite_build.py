"""ProxSuite's build without AVX, for solves that repeat bit for bit.

ProxSuite's package ships three builds of its solver (`proxsuite_pywrap`, `_avx2`, `_avx512`) and its
`__init__` loads the widest one the CPU has. The AVX builds' results depend on where the heap puts the
solver's work memory: the same QP sequence, replayed in fresh processes, solves to different last bits
about half the time (measured with ProxSuite 0.8.0 on this project's MPC QPs: 6 of 6 replays equal with
the plain build, 2 and 3 of 6 differing with the AVX2 and AVX512 ones; an allocation of 8-64 bytes before
the solver flips the AVX512 answer). A lockstep run must repeat bit for bit, so the MPC solves with the
plain build, which also gives the same bits on CPUs with and without AVX. It costs about 10 % more per
solve (about 0.2 ms for the MPC's QP, once per 50 ticks).

`load_proxqp()` makes ProxSuite's loader pick the plain build by answering its CPU-feature questions
during the import. It must run before anything else in the process imports proxsuite (qpsolvers does when
it is imported): ProxSuite cannot load a second build beside the first. When proxsuite was imported
first, `load_proxqp()` raises PlanningError naming the build that was loaded.
"""

from __future__ import annotations

import sys
import types

from services.planning.errors import PlanningError

PLAIN_BUILD = "proxsuite.proxsuite_pywrap"


def load_proxqp() -> types.ModuleType:
    """ProxSuite's `proxqp` module from its plain (no AVX) build (see the module docstring)."""
    if "proxsuite" not in sys.modules:
        no_avx = types.ModuleType("proxsuite.instructionset")
        no_avx.has_AVX512F = no_avx.has_AVX2 = lambda: False  # what proxsuite's loader asks, and nothing more
        sys.modules[no_avx.__name__] = no_avx
        try:
            import proxsuite
        finally:
            del sys.modules[no_avx.__name__]  # the real feature module stays importable for anyone else
    import proxsuite

    build = proxsuite._submodule.__name__
    if build != PLAIN_BUILD:
        raise PlanningError(
            f"proxsuite was imported before services.planning with its {build} build, whose solves do not "
            f"repeat bit for bit; import services.planning.qp before anything that imports proxsuite "
            f"(e.g. qpsolvers), so that it loads {PLAIN_BUILD}"
        )
    return proxsuite.proxqp
