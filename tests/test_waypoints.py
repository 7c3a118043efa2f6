"""``reference.kind: waypoints``: a CSV of t, x, y, θ, validated by line and interpolated with a stated derivative."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from firmware_py.config import ConfigError, load_config
from firmware_py.reference import make_reference
from firmware_py.waypoints import WaypointPath, pchip_slopes
from hil.sim import simulate

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path: Path, rows: str, interpolation: str = "pchip", extra: dict | None = None) -> Path:
    (tmp_path / "wp.csv").write_text(rows)
    cfg = {"reference": {"kind": "waypoints", "waypoints": {"file": "wp.csv", "interpolation": interpolation}},
           "initial": {"x1": [0.0, 0.0, 0.0], "x2": [0.0, 0.0, 0.0]}, **(extra or {})}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _problems(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as e:
        load_config(path)
    return e.value.problems


# a square-ish path, 0.4 m on a side in 8 s per side: ≤ 0.075 m/s (pchip peak 1.5 × the mean 0.05 m/s, below)
SQUARE = """t,x,y,theta
# start at the origin, at rest
0, 0, 0, 0
8, 0.4, 0, 0.2
16, 0.4, 0.4, 0.4
24, 0, 0.4, 0.2
32, 0, 0, 0
"""


def test_pchip_passes_through_the_waypoints_is_c1_and_starts_and_ends_at_rest(tmp_path: Path) -> None:
    (tmp_path / "wp.csv").write_text(SQUARE)
    p = WaypointPath(tmp_path / "wp.csv", "pchip")
    for k, t in enumerate(p.t):
        pos, _ = p.evaluate(t)
        assert pos == pytest.approx([p.q[i][k] for i in range(3)], abs=1e-12)
    assert p.evaluate(0.0)[1] == (0.0, 0.0, 0.0) and p.evaluate(32.0)[1] == (0.0, 0.0, 0.0)
    assert p.evaluate(-1.0)[0] == (0.0, 0.0, 0.0) and p.evaluate(40.0) == ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    # ẋ1d is continuous at every waypoint and is the derivative of x1d (central differences, h = 1e-6)
    for t in (8.0, 16.0, 24.0):
        left, right = np.array(p.evaluate(t - 1e-9)[1]), np.array(p.evaluate(t + 1e-9)[1])
        assert np.abs(left - right).max() < 1e-7
    for t in np.linspace(0.3, 31.7, 37):
        num = (np.array(p.evaluate(t + 1e-6)[0]) - np.array(p.evaluate(t - 1e-6)[0])) / 2e-6
        assert np.abs(num - np.array(p.evaluate(t)[1])).max() < 1e-6
    # shape-preserving: never beyond the waypoints' range (x in [0, 0.4] here)
    xs = np.array([p.evaluate(t)[0][0] for t in np.linspace(0, 32, 3201)])
    assert xs.min() >= -1e-12 and xs.max() <= 0.4 + 1e-12


def test_pchip_bounds_are_the_exact_maxima(tmp_path: Path) -> None:
    (tmp_path / "wp.csv").write_text(SQUARE)
    p = WaypointPath(tmp_path / "wp.csv", "pchip")
    A0, A1 = p.bounds()
    grid = np.linspace(0, 32, 64_001)  # 0.5 ms: a segment's quadratic derivative is off its peak by < 1e-9 there
    vals = np.array([p.evaluate(t) for t in grid])  # (n, 2, 3)
    assert A0 == pytest.approx(np.abs(vals[:, 0, :]).max(axis=0), abs=1e-12)
    assert A1 == pytest.approx(np.abs(vals[:, 1, :]).max(axis=0), abs=1e-9)
    # x: 0 → 0.4 in 8 s, end slope 0 and (sign change at t = 16) slope 0: the cubic 3δ s(1−s)·2 peaks at 1.5 δ
    assert A1[0] == pytest.approx(1.5 * 0.4 / 8, rel=1e-12)


def test_fritsch_carlson_slopes_by_hand() -> None:
    # t = 0, 1, 3; q = 0, 1, 2: δ = 1, 0.5; h = 1, 2 → w1 = 2·2 + 1 = 5, w2 = 2 + 2·1 = 4, d1 = 9/(5/1 + 4/0.5) = 9/13
    assert pchip_slopes([0.0, 1.0, 3.0], [0.0, 1.0, 2.0]) == pytest.approx([0.0, 9 / 13, 0.0])
    assert pchip_slopes([0.0, 1.0, 2.0], [0.0, 1.0, 0.0]) == [0.0, 0.0, 0.0]  # a local maximum: flat


def test_linear_derivative_is_the_segment_slope(tmp_path: Path) -> None:
    (tmp_path / "wp.csv").write_text(SQUARE)
    p = WaypointPath(tmp_path / "wp.csv", "linear")
    assert p.evaluate(4.0) == (pytest.approx((0.2, 0.0, 0.1)), pytest.approx((0.05, 0.0, 0.025)))
    assert p.evaluate(8.0)[1] == pytest.approx((0.0, 0.05, 0.025))  # at a waypoint: the next segment's slope
    assert p.bounds() == ((0.4, 0.4, 0.4), (0.05, 0.05, 0.025))


def test_a_waypoint_config_loads_resolves_the_file_and_tracks(tmp_path: Path) -> None:
    path = _write(tmp_path, SQUARE, extra={"sim": {"horizon": 36.0}})
    cfg = load_config(path)
    assert cfg.reference.waypoints.file == str((tmp_path / "wp.csv").resolve())
    assert make_reference(cfg.reference).bounds()[0] == (0.4, 0.4, 0.4)
    m = simulate(cfg, "blf-dsc").metrics
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    # ends at rest on the last waypoint: tracking error of the last 20 % (held at the origin) a few mm at most
    assert max(m["final_rms_error"]) < 5e-3, m["final_rms_error"]


@pytest.mark.parametrize(("rows", "expected"), [
    ("t,x,y,theta\n0,0,0,0\n2,0.1,0,0\n2,0.2,0,0\n", "line 4: t = 2 s does not increase (previous waypoint, line 3"),
    ("t,x,y,theta\n0,0,0,0\n1,0.1,abc,0\n", "line 3: y = 'abc' is not a number"),
    ("t,x,y,theta\n0,0,0,0\n1,0.1,0\n", "line 3: expected 4 values (t, x, y, theta), got 3"),
    ("time,x,y,yaw\n0,0,0,0\n1,0,0,0\n", "line 1: the header must be exactly t,x,y,theta"),
    ("t,x,y,theta\n0,0,0,0\n", "needs at least 2 waypoints"),
    ("0,0,0,0\n1,0,nan,0\n", "line 2: y = nan is not finite"),
    ("t,x,y,theta\n-1,0,0,0\n1,0,0,0\n", "line 2: t = -1 s is negative"),
])
def test_bad_files_name_the_line_and_value(tmp_path: Path, rows: str, expected: str) -> None:
    problems = _problems(_write(tmp_path, rows))
    assert any(expected in p for p in problems), problems
    assert all(p.startswith(f"reference.waypoints.file: {tmp_path.resolve() / 'wp.csv'}") for p in problems
               if "waypoints" in p)


def test_infeasible_waypoints_name_the_line_and_the_bound(tmp_path: Path) -> None:
    # y = 2.5 m at line 3 is outside kc1[1] = 2 m; x: 1 m in 2 s needs 0.5 m/s (linear) > kc2[0] = 0.3 m/s
    rows = "t,x,y,theta\n0,0,0,0\n10,0,2.5,0\n12,1,0,0\n30,1,0,0\n"
    problems = _problems(_write(tmp_path, rows, "linear"))
    joined = "\n".join(problems)
    assert "line 3: y = 2.5 m is not inside constraints.kc1[1] = 2" in joined
    assert "lines 3-4: |dx/dt| reaches 0.5 m/s (linear), not below constraints.kc2[0] = 0.3" in joined


def test_check_config_on_a_bad_file_is_exit_2_naming_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "t,x,y,theta\n0,0,0,0\n1,0.1,abc,0\n")
    r = subprocess.run([sys.executable, "-m", "firmware_py", "check-config", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "wp.csv line 3: y = 'abc' is not a number" in r.stderr


def test_kind_waypoints_needs_a_file() -> None:
    from firmware_py.config import parse_config

    with pytest.raises(ConfigError) as e:
        parse_config({"reference": {"kind": "waypoints"}})
    assert any("reference.waypoints.file: required when reference.kind is waypoints" in p for p in e.value.problems)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("reference: {kind: waypoints, waypoints: {file: nowhere.csv}}\n")
    (problem,) = _problems(path)
    assert problem.startswith("reference.waypoints.file: ") and "nowhere.csv: cannot read the waypoint file" in problem
