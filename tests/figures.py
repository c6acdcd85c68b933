"""Comparing two runs' figures (metrics.json dicts) in tests."""

from __future__ import annotations

import math

FLOAT_LEVEL = 1e-9
"""Relative tolerance of "the same figures" between two lockstep runs of one seed. A run whose logic went
another way (a command skipped, a task paused, a fallback taken) differs by 1e-6 relative or more (213e41c's
race: 4.73 against 4.515 µm); float rounding alone stays near 1e-15. One such float-level difference was
seen in session 7 between a lockstep irm-grid run alone and beside busy loops (the MPC's plan at tick 600
differed in the 16th digit with the same state, horizon and IRM answer; issue #16's notes): the cause is
open, so the lockstep equality tests hold to this, not bit for bit."""


def figure_differences(a: dict, b: dict, rel: float = FLOAT_LEVEL, skip: tuple[str, ...] = ()) -> list[str]:
    """The figures of two metrics dicts that differ by more than `rel` relative (floats) or at all (the rest:
    counts, flags, fallbacks), those of `skip` (wall-clock figures) left out."""
    assert a.keys() == b.keys()
    bad = []
    for key in a:
        if key in skip:
            continue
        x, y = a[key], b[key]
        if isinstance(x, float) and isinstance(y, float):
            if not math.isclose(x, y, rel_tol=rel, abs_tol=0.0):
                bad.append(f"{key}: {x!r} != {y!r}")
        elif x != y:
            bad.append(f"{key}: {x!r} != {y!r}")
    return bad


def float_level(a: dict, b: dict) -> list[str]:
    """The float figures that differ at all (within FLOAT_LEVEL): printed, so a log shows when it happens."""
    return [k for k in a if isinstance(a[k], float) and isinstance(b.get(k), float) and a[k] != b[k]]
