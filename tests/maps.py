"""Settings of the small, coarse voxel IRMs the tests build (seconds, not the demo's minutes)."""

from __future__ import annotations

import math

from irm_model.sampling import BuildConfig


def tiny_build_config(samples: int, **overrides: object) -> BuildConfig:
    """`samples` joint samples at 10 cm, 45-degree orientation cells and 16 azimuth bins, eager, quiet;
    `overrides` change any BuildConfig field."""
    fields = {
        "samples": samples,
        "position_res_m": 0.1,
        "angle_res_rad": math.pi / 4,
        "azimuth_bins": 16,
        "compile": False,
        "progress": False,
    }
    return BuildConfig(**{**fields, **overrides})
