"""`irmpc bench mpc`: the figures it promises are there (values are timings: not asserted on)."""

import argparse

from services.bench import mpc as bench


def test_bench_mpc_reports_the_split_per_tick():
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = bench.run(parser.parse_args(["--irm", "analytic", "--ticks", "12", "--runs", "1"]))
    for key in ("tick_ms", "qp_ms", "irm_ms", "linearize_ms"):
        assert set(out[key]) >= {"median", "p99"}
        assert out[key]["median"] >= 0
    assert out["irm_source"].startswith("analytic")
    assert out["ticks"] == 12 - bench.WARMUP_TICKS
    assert out["statuses"] == {"solved": 12} and out["fallbacks"] == {}
    assert out["kkt_max"]["dual"] < 1e-6
    if out["crosscheck"]["solver"]:
        assert out["crosscheck"]["max_abs_diff"] < 1e-6
