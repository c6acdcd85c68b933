"""The comparison of planners on one scenario: a Markdown table, CSV, JSON and a figure like the paper's Fig. 2."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures go to files
import matplotlib.pyplot as plt  # noqa: E402

from services.experiments.metrics import RunFigures, TimeSeries  # noqa: E402

TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (field, header, format)
    # µm and µrad: the simulated errors are ~1 µm, and millimetres would round every planner to 0.001
    ("ee_pos_rms_m", "EE pos RMS [µm]", "{:.3f}"),
    ("ee_pos_max_m", "EE pos max [µm]", "{:.2f}"),
    ("ee_rot_rms_rad", "EE rot RMS [µrad]", "{:.2f}"),
    ("manip_mean", "manip. mean", "{:.4f}"),
    ("manip_min", "manip. min", "{:.4f}"),
    ("sigma_min_min", "min σ(J)", "{:.4f}"),
    ("near_limit_fraction", "near limits [%]", "{:.1f}"),
    ("base_path_m", "base path [m]", "{:.2f}"),
    ("irm_ratio_mean", "IRM ratio mean", "{:.3f}"),
    ("collisions", "collisions", "{}"),
    ("success", "success", "{!s}"),
)
_SCALE = {"ee_pos_rms_m": 1e6, "ee_pos_max_m": 1e6, "ee_rot_rms_rad": 1e6, "near_limit_fraction": 100.0}


# the realistic profile's errors are millimetres: the same columns in mm and mrad
MM_COLUMNS: tuple[tuple[str, str, str], ...] = tuple(
    (k, h.replace("[µm]", "[mm]").replace("[µrad]", "[mrad]"), "{:.3f}" if k.startswith("ee_") else fmt)
    for k, h, fmt in TABLE_COLUMNS
)
_MM_SCALE = {**_SCALE, "ee_pos_rms_m": 1e3, "ee_pos_max_m": 1e3, "ee_rot_rms_rad": 1e3}


def markdown_table(figures: list[RunFigures], *, millimetres: bool = False) -> str:
    """One row per planner. Only figures of the simulation: a lockstep run repeats them bit for bit (the
    wall-clock solve times are in the JSON and CSV). `millimetres`: errors in mm / mrad, not µm / µrad."""
    columns, scale = (MM_COLUMNS, _MM_SCALE) if millimetres else (TABLE_COLUMNS, _SCALE)
    head = "| planner | " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|---" * (len(columns) + 1) + "|"
    rows = []
    for f in figures:
        d = f.as_dict()
        cells = [
            "—" if d[k] is None else fmt.format(d[k] * scale[k] if k in scale else d[k])
            for k, _, fmt in columns
        ]
        rows.append(f"| {f.planner} | " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows]) + "\n"


def write_csv(figures: list[RunFigures], path: Path) -> None:
    flat = [
        {k: (json.dumps(v) if isinstance(v, dict) else v) for k, v in f.as_dict().items()} for f in figures
    ]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(flat[0]))
        writer.writeheader()
        writer.writerows(flat)


def figure(figures: list[RunFigures], series: list[TimeSeries], path: Path, title: str) -> plt.Figure:
    """EE position error and manipulability over time for every planner (the paper's Fig. 2), plus base
    paths; axes in the tables' units (µm, m) with plain tick labels (no offset, no powers of ten)."""
    from matplotlib.ticker import MaxNLocator, StrMethodFormatter

    fig, axes = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)
    for f, s in zip(figures, series, strict=True):
        axes[0].plot(s.t_s, [e * 1e6 for e in s.ee_pos_err_m], label=f.planner, lw=1.2)
        axes[1].plot(s.t_s, s.manipulability, label=f.planner, lw=1.2)
        axes[2].plot(s.base_x_m, s.base_y_m, label=f.planner, lw=1.2)
    axes[0].set(ylabel="EE position error [µm]", xlabel="sim time [s]", title=title)
    axes[0].set_ylim(bottom=0.0)
    axes[1].set(ylabel="manipulability sqrt(det(J Jᵀ))", xlabel="sim time [s]")
    axes[2].set(xlabel="base x [m]", ylabel="base y [m]", title="base paths (world)")
    axes[2].set_aspect("equal", adjustable="datalim")
    formats = ("{x:.2f}", "{x:.3f}", "{x:.2f}")  # µm; manipulability; m
    for ax, fmt in zip(axes, formats, strict=True):
        ax.yaxis.set_major_locator(MaxNLocator(nbins=6, min_n_ticks=3))
        ax.yaxis.set_major_formatter(StrMethodFormatter(fmt))
        ax.xaxis.set_major_formatter(StrMethodFormatter("{x:.1f}"))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def comparison_json(figures: list[RunFigures]) -> dict:
    """`planners.<name>` with every figure (the `irmpc compare --json` contract)."""
    return {
        "scenario": figures[0].scenario if figures else "",
        "planners": {f.planner: f.as_dict() for f in figures},
    }
