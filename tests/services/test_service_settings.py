"""The arm, irm and recorder services' settings: the flags they have always had, with the same defaults,
read into one dataclass each (and from a TOML file the same way)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from irm_model.grid import DEFAULT_MAP_PATH
from irm_model.learned import DEFAULT_WEIGHTS_PATH
from services.arm.core import ArmGains
from services.arm.service import ArmSettings
from services.arm.service import add_arguments as arm_arguments
from services.irm.service import IrmSettings
from services.irm.service import add_arguments as irm_arguments
from services.recorder.service import RecorderSettings
from services.recorder.service import add_arguments as recorder_arguments
from services.settings import SettingsError, load_settings, settings_from_args


def _parse(add: object, cls: type, argv: list[str]) -> tuple[object, argparse.Namespace]:
    args = add(argparse.ArgumentParser()).parse_args(argv)
    return settings_from_args(cls, args), args


def test_arm_flags_and_defaults():
    s, _ = _parse(arm_arguments, ArmSettings, [])
    assert (s.scenario, s.nullspace, s.mpc_period_ticks, s.horizon_steps, s.horizon_dt_s) == (
        "linear",
        "manip",
        50,
        20,
        0.05,
    )
    assert s.gains() == ArmGains()
    s, _ = _parse(arm_arguments, ArmSettings, ["--kp", "400", "--kd", "40", "--nullspace", "posture"])
    g = s.gains()
    assert (g.kp_pos, g.kp_rot, g.kd_pos, g.kd_rot, s.nullspace) == (400.0, 400.0, 40.0, 40.0, "posture")
    with pytest.raises(SystemExit):
        _parse(arm_arguments, ArmSettings, ["--nullspace", "other"])


def test_irm_flags_and_defaults():
    s, _ = _parse(irm_arguments, IrmSettings, [])
    assert s == IrmSettings(
        backend="learned",
        weights_path=DEFAULT_WEIGHTS_PATH,
        map_path=DEFAULT_MAP_PATH,
        device="cpu",
        latency_budget_ms=100.0,
        latency_strikes=3,
        torch_threads=1,
        status_period_s=1.0,
    )
    s, _ = _parse(irm_arguments, IrmSettings, ["--backend", "grid", "--map", "m.npz", "--weights", "w"])
    assert (s.backend, s.map_path, s.weights_path) == ("grid", Path("m.npz"), Path("w"))


def test_recorder_flags_and_defaults(tmp_path):
    s, args = _parse(recorder_arguments, RecorderSettings, ["--out", "x.mcap"])
    assert args.out == Path("x.mcap")
    assert s == RecorderSettings("irmpc/**", None, 50.0, 1024, "zstd", None, False)
    s, _ = _parse(recorder_arguments, RecorderSettings, ["--out", "x", "--duration", "3", "--history"])
    assert (s.duration_s, s.history) == (3.0, True)
    with pytest.raises(SystemExit):  # --out is required of the service
        _parse(recorder_arguments, RecorderSettings, [])
    f = tmp_path / "recorder.toml"
    f.write_text('[recorder]\nflush_ms = 20\ncompression = "lz4"\n')
    s = load_settings(RecorderSettings, f, "recorder")
    assert (s.flush_ms, s.compression) == (20.0, "lz4")
    f.write_text('[recorder]\ncompression = "gzip"\n')
    with pytest.raises(SettingsError, match="valid"):
        load_settings(RecorderSettings, f, "recorder")
