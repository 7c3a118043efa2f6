"""Figures (tools/figures.py): ``omr sim`` figures from a SimResult, ``omr plot DIR`` from trace.csv files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from firmware_py.config import load_config
from hil.sim import simulate
from tools import figures
from tools.cli import UsageError, main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MIN_PNG_BYTES = 10_000  # a blank 900×750 canvas is ~5 kB; real panels with text and lines are far larger


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def short_runs(cfg):
    return {name: simulate(cfg, name, duration=2.0) for name in ("blf-dsc", "quadratic-dsc", "pd")}


def assert_png(path: Path) -> None:
    assert path.is_file(), f"missing {path}"
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path}: not a PNG"
    assert len(data) > MIN_PNG_BYTES, f"{path}: suspiciously small ({len(data)} bytes)"
    # IHDR: width and height, big-endian, right after the 8-byte magic + 8-byte chunk header
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert w >= 600 and h >= 600, f"{path}: {w}×{h}"


def pngs(folder: Path) -> set[str]:
    return {p.name for p in folder.glob("*.png")}


# ------------------------------------------------------------------------------------------------ omr sim
def test_run_figures_blf(cfg, short_runs, tmp_path):
    written = figures.run_figures(cfg, short_runs["blf-dsc"], tmp_path)
    assert [p.name for p in written] == list(figures.FIGURES)
    assert pngs(tmp_path) == set(figures.FIGURES)
    for name in figures.FIGURES:
        assert_png(tmp_path / name)
    b = json.loads((tmp_path / "bounds.json").read_text())
    assert b["controller"] == "blf-dsc"
    assert b["kc2"] == list(cfg.constraints.kc2) and b["kb1"] == list(cfg.dsc.kb1)
    assert figures.Bounds.from_json(tmp_path / "bounds.json") == figures.Bounds.from_config(cfg)


def test_run_figures_pd_skips_adaptive_panels(cfg, short_runs, tmp_path):
    written = figures.run_figures(cfg, short_runs["pd"], tmp_path)
    assert [p.name for p in written] == list(figures.PD_FIGURES)
    assert pngs(tmp_path) == set(figures.PD_FIGURES)  # no nn.png / adaptive.png
    for name in figures.PD_FIGURES:
        assert_png(tmp_path / name)


def test_comparison_figures(cfg, short_runs, tmp_path):
    written = figures.comparison_figures(cfg, list(short_runs.values()), tmp_path)
    assert [p.name for p in written] == list(figures.COMPARISON_FIGURES)
    for name in figures.COMPARISON_FIGURES:
        assert_png(tmp_path / name)


def test_table_from_result_matches_trace_csv(cfg, short_runs, tmp_path):
    """The table omr sim draws from is exactly what trace.csv holds (same code path for omr plot)."""
    from hil.sim import write_run

    res = short_runs["blf-dsc"]
    folder = write_run(res, tmp_path, cfg.sim.trace_every)
    mem = figures.table_from_result(res, cfg.sim.trace_every)
    disk = figures.read_table(folder / "trace.csv")
    assert mem.keys() == disk.keys()
    for k in mem:
        np.testing.assert_allclose(disk[k], mem[k], rtol=1e-8, atol=1e-12, err_msg=k)


def test_alpha_dot_is_numerical_derivative():
    t = np.linspace(0.0, 2.0, 201)
    tb = {"t": t, "alpha_x": np.sin(t), "alpha_y": t**2, "alpha_theta": 3.0 * t}
    ad = figures.alpha_dot(tb)
    np.testing.assert_allclose(ad[1:-1, 0], np.cos(t[1:-1]), atol=1e-4)
    np.testing.assert_allclose(ad[1:-1, 1], 2 * t[1:-1], atol=1e-9)
    np.testing.assert_allclose(ad[:, 2], 3.0, atol=1e-9)


def test_decimation_keeps_extremes_and_limit():
    n = 123_457
    y = np.sin(np.linspace(0, 60, n))
    y[40_000] = 25.0  # a one-sample spike (e.g. a torque peak) must survive
    y[90_001] = -7.0
    i = figures.decimate_indices(y)
    assert len(i) <= figures.MAX_POINTS
    assert i[0] == 0 and i[-1] == n - 1 and np.all(np.diff(i) > 0)
    assert 40_000 in i and 90_001 in i
    assert np.array_equal(figures.decimate_indices(y[:100]), np.arange(100))


# ----------------------------------------------------------------------------------------------- omr plot
def test_omr_plot_regenerates_sim_folder(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["sim", "--duration", "2", "--controller", "all", "--no-figures", "--out", str(out)])
    assert rc == 0
    assert not list(out.rglob("*.png"))
    capsys.readouterr()

    assert main(["plot", str(out)]) == 0
    printed = capsys.readouterr().out
    for name in ("blf-dsc", "quadratic-dsc"):
        assert pngs(out / name) == set(figures.FIGURES)
        for f in figures.FIGURES:
            assert_png(out / name / f)
    assert pngs(out / "pd") == set(figures.PD_FIGURES)
    for f in figures.COMPARISON_FIGURES:
        assert_png(out / f)
    assert "compare_torque.png" in printed and "pd" in printed


def test_omr_plot_single_run_folder_and_config(tmp_path):
    out = tmp_path / "run"
    assert main(["sim", "--duration", "1", "--controller", "pd", "--no-figures", "--out", str(out)]) == 0
    paper = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"
    assert main(["plot", str(out / "pd"), "--config", str(paper)]) == 0
    assert pngs(out / "pd") == set(figures.PD_FIGURES)
    assert not list(out.glob("compare_*.png"))  # one run: no comparison


def test_omr_plot_uses_bounds_json(cfg, short_runs, tmp_path, monkeypatch):
    """A bounds.json beside the trace (written by omr sim) wins over the default config."""
    from hil.sim import write_run

    folder = write_run(short_runs["blf-dsc"], tmp_path, cfg.sim.trace_every)
    b = figures.Bounds.from_config(cfg)
    odd = figures.Bounds(b.kc1, (0.5, 0.5, 0.5), b.kb1, b.kb2, b.tau_min, b.tau_max)
    odd.write(folder / "bounds.json", controller="blf-dsc")
    seen = []

    def spy(tb, bounds, controller, out):  # records what would be drawn (drawing is tested above)
        seen.append((bounds, controller))
        return []

    monkeypatch.setattr(figures, "trace_figures", spy)
    figures.plot_dir(tmp_path)
    assert seen == [(odd, "blf-dsc")]
    seen.clear()
    figures.plot_dir(tmp_path, cfg)  # --config wins over bounds.json
    assert seen == [(b, "blf-dsc")]


def test_omr_plot_without_trace_is_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "no trace.csv" in err and "Traceback" not in err
    assert main(["plot", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_omr_plot_bad_trace_is_exit_2(tmp_path, capsys):
    d = tmp_path / "blf-dsc"
    d.mkdir()
    (d / "trace.csv").write_text("t,x,y\n0,1,2\n")
    assert main(["plot", str(tmp_path)]) == 2
    assert "missing trace columns" in capsys.readouterr().err
    (d / "trace.csv").write_text("t,x\n0,oops\n")
    assert main(["plot", str(tmp_path)]) == 2
    assert "cannot read the trace" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ matplotlib missing
def test_missing_matplotlib_is_a_usage_error(cfg, short_runs, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    with pytest.raises(UsageError, match=r"figures need matplotlib: pip install 'omni-dsc\[plot\]'"):
        figures.run_figures(cfg, short_runs["pd"], tmp_path)
    assert not list(tmp_path.iterdir())  # failed before writing anything
    out = tmp_path / "run"
    assert main(["sim", "--duration", "0.5", "--controller", "pd", "--out", str(out)]) == 2
    assert "figures need matplotlib" in capsys.readouterr().err
    assert main(["plot", str(out)]) == 2
    assert "--no-figures" in capsys.readouterr().err


def test_import_does_not_pull_matplotlib():
    """The robot-side install has no matplotlib: importing the module (and the CLI) must not need it."""
    code = "import sys, tools.cli, tools.figures; sys.exit('matplotlib' in sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
