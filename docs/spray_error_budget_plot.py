"""docs/spray_error_budget.png from docs/spray_error_budget.py's output folder (rows.jsonl, *.npy).

PYTHONPATH=$PWD python docs/spray_error_budget_plot.py /tmp/spray_budget docs/spray_error_budget.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main(src: Path, dst: Path, worst: int = 18) -> None:
    rows = [json.loads(x) for x in (src / "rows.jsonl").read_text().splitlines()]
    rows = {r["seed"]: r for r in rows if r["tag"] == "main" and not r["off"]}
    seeds = sorted(rows)
    ee = np.array([rows[s]["ee_rms_mm"] for s in seeds])
    est = np.array([rows[s]["est_at_ee_rms_mm"] for s in seeds])
    sigma = np.mean([rows[s]["ekf_sigma_ee_mm"] for s in seeds])
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.2))
    a0.plot([2.5, 6.5], [2.5, 6.5], color="0.7", lw=0.8, label="EE RMS = estimate's error at the EE")
    a0.scatter(est, ee, c=np.where(ee >= 5.0, "tab:red", "tab:blue"), zorder=3)
    for s, x, y in zip(seeds, est, ee, strict=True):
        a0.annotate(str(s), (x, y), textcoords="offset points", xytext=(4, -3), fontsize=7)
    a0.axhline(5.0, color="tab:red", lw=0.8, ls="--", label="success threshold 5 mm")
    a0.axvline(sigma, color="tab:green", lw=0.8, ls=":", label=f"EKF's own σ at the EE ({sigma:.2f} mm)")
    a0.set_xlabel("base estimate's error at the EE, RMS [mm]")
    a0.set_ylabel("EE RMS (truth) [mm]")
    a0.set_title("spray, realistic, irm-grid, 20 seeds")
    a0.legend(fontsize=7, loc="upper left")
    a = np.load(src / f"main_irm-grid_s{worst}.npy")
    t = a[:, 0] * 1e-3
    a1.plot(t, np.linalg.norm(a[:, 4:6], axis=1) * 1e3, lw=0.7, label="|estimate's error at the EE| (xy)")
    a1.plot(t, np.linalg.norm(a[:, 7:10], axis=1) * 1e3, lw=0.7, label="|arm's error in its own frame|")
    a1.plot(t, np.sqrt(a[:, 14]) * 1e3, color="tab:green", lw=1.2, label="EKF's σ at the EE, sqrt(J P Jᵀ)")
    a1.axhline(5.0, color="tab:red", lw=0.8, ls="--")
    a1.set_xlabel("t [s]")
    a1.set_ylabel("[mm]")
    a1.set_title(f"seed {worst}")
    a1.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(dst, dpi=120)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
