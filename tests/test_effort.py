"""The ``effort`` block of metrics.json (issue 7) against signals with known answers, and in ``omr sim``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.metrics import effort_metrics
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"
TS = 1e-3


def _signals(n=20_000):
    t = np.arange(n) * TS
    tau = np.empty((n, 3))
    tau[:, 0] = 0.5  # constant
    tau[:, 1] = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # bang-bang between the limits every cycle
    tau[:, 2] = 0.3 * np.sin(2 * math.pi * 1.0 * t)  # 1 Hz sine
    return t, tau


def test_known_answers():
    t, tau = _signals()
    v = tau.copy()
    v[:, 1] *= 2.0  # the demand beyond the limits on wheel 2
    e = effort_metrics(tau, v, np.linspace(0.0, 0.7, len(t)), [1, 1, 1], [1, 1, 1], TS, 10.0)
    assert e["transient_s"] == 10.0 and e["window_s"] == pytest.approx(10.0)
    # rms: 0.5; 1; 0.3/√2
    assert e["tau_rms"] == pytest.approx([0.5, 1.0, 0.3 / math.sqrt(2)], rel=1e-6)
    # Σ|Δτ| per second: 0; 2 N·m every 1 ms = 2000 N·m/s; a sine of amplitude A at f Hz moves 4 A f = 1.2 N·m/s
    assert e["tv_rate"][0] == 0.0
    assert e["tv_rate"][1] == pytest.approx(2000.0, rel=1e-12)
    assert e["tv_rate"][2] == pytest.approx(1.2, rel=1e-3)
    # time at ±τ_max: never, always, never
    assert e["saturation_fraction"] == [0.0, 1.0, 0.0]
    assert e["rho_hat_final"] == pytest.approx(0.7)


def test_window_starts_at_the_transient_and_counts_the_step_into_it():
    n = 20_000
    tau = np.zeros((n, 3))
    tau[10_000:, 0] = 0.2  # a step exactly at t = 10 s: its Δτ belongs to the window (from the cycle before)
    tau[9_000, 1] = 0.9  # a spike inside the transient: left out
    e = effort_metrics(tau, tau, None, [1, 1, 1], [1, 1, 1], TS, 10.0)
    assert e["tv_rate"][0] == pytest.approx(0.2 / 10.0)
    assert e["tv_rate"][1] == 0.0 and e["rho_hat_final"] is None
    short = effort_metrics(tau[:5000], tau[:5000], None, [1, 1, 1], [1, 1, 1], TS, 10.0)
    assert short["window_s"] == 0.0 and short["tau_rms"] == [None, None, None]


def test_omr_sim_writes_and_prints_the_effort_block(tmp_path, capsys):
    assert main(["sim", "--config", str(PAPER), "--controller", "blf-dsc", "--duration", "12", "--out",
                 str(tmp_path), "--no-figures"]) == 0
    m = json.loads((tmp_path / "blf-dsc" / "metrics.json").read_text())
    e = m["effort"]
    assert e["transient_s"] == load_config(PAPER).metrics.transient_s == 10.0
    assert e["window_s"] == pytest.approx(2.0)
    # the paper scenario in sim (issue 7's table: 0.035, 0.029, 0.389 N·m rms; Σ|Δτ|/s ≈ 0.01–0.02; 0 % at the
    # limits): here over 10–12 s only
    assert max(e["tv_rate"]) < 0.1 and e["saturation_fraction"] == [0.0, 0.0, 0.0]
    assert 0.0 < e["rho_hat_final"] < 0.05
    out = capsys.readouterr().out
    assert "Σ|Δτ| per s" in out and "rho_hat end" in out
