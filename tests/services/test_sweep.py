"""`irmpc sweep`: the statistics (pure), the command as a user runs it (only JSON on stdout, the files,
Fig. 3's rendered frames), bad input refused before anything runs, and Ray giving the local results."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from services.errors import ServicesError
from services.experiments import sweep as sw
from services.experiments.render import render_frames
from services.experiments.runner import RunSettings
from services.procs import ROOT

PLANNERS_CHEAP = ["fixed", "wholebody"]  # no IRM map needed; their bases move differently


def _result(planner: str, seed: int, **figures) -> sw.JobResult:
    base = dict.fromkeys(sw.METRICS, 0.0)
    base.update(figures)
    return sw.JobResult(planner, seed, base, [0.0], [0.0], [0.0])


# ------------------------------------------------------------------------------------------ pure


def test_seeds_are_a_count_or_a_list_of_integers():
    assert sw.parse_seeds("3") == [0, 1, 2]
    assert sw.parse_seeds("0,3,7") == [0, 3, 7]
    for bad in ("0,a,3", "x", "1.5", "0,0", "0"):
        with pytest.raises(ServicesError, match="--seeds"):
            sw.parse_seeds(bad)


def test_unknown_planners_are_named_with_the_valid_ones():
    with pytest.raises(ServicesError, match=r"--planners: unknown \['nope'\]; valid: irm-grid"):
        sw.parse_planners("wholebody,nope")


def test_mean_interval_is_a_seeded_percentile_bootstrap_of_the_mean():
    x = np.array([1.0, 2.0, 4.0, 8.0, 3.0, 5.0])
    mean, lo, hi = sw.mean_interval(x)
    assert mean == pytest.approx(x.mean())
    assert lo < mean < hi and x.min() <= lo and hi <= x.max()
    assert sw.mean_interval(x) == (mean, lo, hi)  # seeded: the same interval every time
    assert sw.mean_interval(np.full(5, 2.5)) == (2.5, 2.5, 2.5)  # a constant's interval is itself


def test_paired_differences_and_wilcoxon_against_the_baseline():
    seeds = list(range(8))
    manip_wb = np.linspace(0.05, 0.06, 8)
    gain = np.array([0.02, 0.03, 0.025, 0.021, 0.028, 0.03, 0.022, 0.027])
    results = [_result("wholebody", s, manip_mean=manip_wb[s]) for s in seeds]
    results += [_result("irm-grid", s, manip_mean=manip_wb[s] + gain[s]) for s in seeds]
    summary = sw.summarize(results, ["irm-grid", "wholebody"], seeds)
    pm = summary["paired"]["irm-grid"]["manip_mean"]
    assert pm["diff_mean"] == pytest.approx(gain.mean())
    assert pm["ci_low"] <= gain.mean() <= pm["ci_high"]
    assert pm["p_value"] == pytest.approx(stats.wilcoxon(gain).pvalue)  # all 8 positive: 2 / 2^8
    assert pm["p_value"] == pytest.approx(2 / 256)
    # equal everywhere: no difference to rank, p = 1
    assert summary["paired"]["irm-grid"]["collisions"]["p_value"] == 1.0
    assert "wholebody" not in summary["paired"]
    claim = sw.claims(summary)["irm-grid"]
    assert claim["manip_mean_ratio"] == pytest.approx((manip_wb + gain).mean() / manip_wb.mean())
    assert claim["manip_mean_holds"] is True  # ratio 1.46, p 0.0078


# ------------------------------------------------------------------------------------------ the command


def _sweep(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "sweep", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_a_seed_list_that_is_not_integers_is_refused_and_nothing_runs(tmp_path):
    res = _sweep("--seeds", "0,one,2", "--planners", "fixed", "--out", str(tmp_path / "s"), "--json")
    assert res.returncode == 2
    assert "--seeds" in res.stderr and "0,3,7" in res.stderr
    assert res.stdout == "" and not (tmp_path / "s").exists()


def test_an_unknown_fidelity_is_refused_and_nothing_runs(tmp_path):
    res = _sweep("--fidelity", "perfect", "--planners", "fixed", "--out", str(tmp_path / "s"))
    assert res.returncode == 2 and "--fidelity" in res.stderr and "ideal, realistic" in res.stderr
    assert not (tmp_path / "s").exists()
    res = _sweep("--fidelity-off", "sunshine", "--planners", "fixed", "--out", str(tmp_path / "s"))
    assert res.returncode == 2 and "--fidelity-off" in res.stderr and "friction" in res.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.slow
def test_sweep_json_only_on_stdout_files_and_figures(tmp_path):
    out = tmp_path / "s"
    res = _sweep(
        "--scenario", "linear", "--planners", ",".join(PLANNERS_CHEAP), "--seeds", "0,1",
        "--duration-s", "2", "--jobs", "2", "--fidelity", "realistic", "--out", str(out), "--json",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(res.stdout)  # nothing but the JSON
    assert data["seeds"] == [0, 1] and data["fidelity"] == "realistic" and data["scenario"] == "linear"
    for p in PLANNERS_CHEAP:
        for m in sw.METRICS:
            assert set(data["planners"][p][m]) == {"mean", "ci_low", "ci_high"}
    assert set(data["paired"]) == {"fixed"}
    assert set(data["paired"]["fixed"]["manip_min"]) == {"diff_mean", "ci_low", "ci_high", "p_value"}
    folder = out / "linear"
    assert json.loads((folder / "sweep.json").read_text())["planners"] == data["planners"]
    runs = json.loads((folder / "runs.json").read_text())
    assert len(runs) == 4 and {r["fidelity"] for r in runs} == {"realistic"}  # the runs got the profile
    assert len({r["ee_pos_rms_m"] for r in runs if r["planner"] == "fixed"}) == 2  # seeds draw the plant
    assert "| fixed |" in (folder / "sweep.md").read_text()
    for name in ("fig2.png", "fig3.png"):
        assert (folder / name).stat().st_size > 10_000
    assert "sweep" in res.stderr  # the progress bar goes to stderr


@pytest.mark.slow
def test_fig3_frames_are_not_blank_and_differ_between_planners():
    """The configurations of two planners at the end of a 2 s run, rendered offscreen."""
    settings = RunSettings(duration_s=2.0)
    ticks = sw.snapshot_ticks(2.0)
    frames = {}
    for p in PLANNERS_CHEAP:
        res = sw.run_job(sw.Job("linear", p, 0, settings, ticks))
        assert sorted(res.qpos) == list(ticks)
        frames[p] = render_frames("linear", [res.qpos[t] for t in ticks])
    for imgs in frames.values():
        for img in imgs:
            assert img.shape == (240, 320, 3) and img.dtype == np.uint8
            assert img.astype(float).var() > 50.0  # a scene, not a flat colour
    first = [np.asarray(f, dtype=float) for f in (frames["fixed"][0], frames["wholebody"][0])]
    last = [np.asarray(f, dtype=float) for f in (frames["fixed"][-1], frames["wholebody"][-1])]
    assert np.abs(first[0] - first[1]).mean() < np.abs(last[0] - last[1]).mean()  # they part over time
    assert np.abs(last[0] - last[1]).mean() > 0.5


@pytest.mark.slow
def test_a_ray_sweep_gives_the_local_sweeps_results_bit_for_bit():
    """A real local Ray instance (ray.init(num_cpus=...)) runs the same jobs as local processes."""
    import ray

    seeds = [0, 1]
    jobs = sw.make_jobs("linear", PLANNERS_CHEAP, seeds, RunSettings(duration_s=0.5), 0.5)
    local = sw.run_local(jobs, 2)
    on_ray = sw.run_ray(jobs, "local")
    assert not ray.is_initialized()  # the instance it started is shut down
    wall = {"solve_ms_median", "solve_ms_p99"}
    for a, b in zip(local, on_ray, strict=True):
        assert (a.planner, a.seed) == (b.planner, b.seed)
        assert {k: v for k, v in a.figures.items() if k not in wall} == {
            k: v for k, v in b.figures.items() if k not in wall
        }
        assert a.ee_pos_err_m == b.ee_pos_err_m and a.qpos == b.qpos
    assert sw.summarize(local, PLANNERS_CHEAP, seeds) == sw.summarize(on_ray, PLANNERS_CHEAP, seeds)


@pytest.mark.slow
def test_bench_sweep_reports_its_figures():
    """`irmpc bench sweep --json`: the real-time factor and the runs per hour (measured, not judged)."""
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "sweep", "--json", "--planner", "fixed",
         "--duration-s", "0.3", "--jobs", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(res.stdout)
    assert data["inproc_real_time_factor"] > 0 and data["runs_per_hour"] > 0
    assert data["inproc_real_time_factor_cpu"] > 0 and data["inproc_cpu_s"] > 0
    assert data["jobs"] == 1 and data["planner"] == "fixed" and data["duration_s"] == 0.3
    assert data["fidelity"] == "realistic"  # the sweeps' profile by default
