"""A reference from a waypoint file: CSV of t, x, y, θ, interpolated to x1d(t) and ẋ1d(t).

File: one waypoint per line, ``t, x, y, theta`` in s, m, m, rad; an optional header line naming exactly those
columns; blank lines and ``#`` comments are skipped. Times strictly increase from t₀ ≥ 0; at least two waypoints.
Before t₀ the reference holds the first waypoint, after the last one it holds the last (ẋ1d = 0 there).

Interpolation (per axis, on each segment [t_k, t_k+1] of length h_k, slope δ_k = (q_k+1 − q_k)/h_k):

* ``pchip`` — piecewise cubic Hermite with Fritsch–Carlson slopes (Fritsch & Carlson 1980, SIAM J. Numer. Anal.
  17(2); the rule of scipy's PchipInterpolator): d_k = 0 where δ_k−1, δ_k differ in sign or one is zero, else
  the weighted harmonic mean (w1 + w2)/(w1/δ_k−1 + w2/δ_k), w1 = 2h_k + h_k−1, w2 = h_k + 2h_k−1; d = 0 at the
  first and last waypoint, so that x1d is C1 across the holds. ẋ1d is continuous. The cubic stays within the
  values of its two waypoints (shape-preserving), so A0 = max |waypoint|; A1 = max |ẋ1d| is the exact maximum
  of each segment's quadratic derivative (ends and vertex).
* ``linear`` — straight segments; ẋ1d is the segment's slope δ_k (a step at every waypoint; at a waypoint the
  next segment's), so A0 = max |waypoint| and A1 = max |δ_k|. The DSC's differentiator sees those steps in α.

Feasibility (CONTROL.md §2: |x1d| ≤ A0 < k_c1, |ẋ1d| ≤ A1 < k_c2) is checked per waypoint and per segment by
:meth:`WaypointPath.problems`, so a message names the file, the line and the value.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from pathlib import Path

from firmware_py.schema import ConfigError

INTERPOLATIONS = ("pchip", "linear")
COLUMNS = ("t", "x", "y", "theta")
_UNIT = ("m", "m", "rad")
_RATE = ("m/s", "m/s", "rad/s")
_AXIS = ("x", "y", "theta")


def read_waypoints(path: Path, key: str = "reference.waypoints.file") -> tuple[list[float], list[list[float]],
                                                                               list[int]]:
    """Parse the file: (times, [x, y, θ] per waypoint, line number per waypoint); ConfigError naming the line."""
    where = f"{key}: {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError([f"{where}: cannot read the waypoint file ({getattr(e, 'strerror', None) or e})"]) from None
    times: list[float] = []
    poses: list[list[float]] = []
    lines: list[int] = []
    problems: list[str] = []
    header_seen = False
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        if not times and not header_seen and any(_not_number(c) for c in cells):
            if [c.lower() for c in cells] != list(COLUMNS):
                problems.append(f"{where} line {n}: the header must be exactly {','.join(COLUMNS)}, got {line!r}")
            header_seen = True
            continue
        if len(cells) != 4:
            problems.append(f"{where} line {n}: expected 4 values (t, x, y, theta), got {len(cells)}: {line!r}")
            continue
        vals = []
        for col, c in zip(COLUMNS, cells):
            try:
                v = float(c)
            except ValueError:
                problems.append(f"{where} line {n}: {col} = {c!r} is not a number")
                break
            if not math.isfinite(v):
                problems.append(f"{where} line {n}: {col} = {c} is not finite")
                break
            vals.append(v)
        else:
            t = vals[0]
            if t < 0.0:
                problems.append(f"{where} line {n}: t = {c_fmt(t)} s is negative (times start at 0 or later)")
            elif times and t <= times[-1]:
                problems.append(f"{where} line {n}: t = {c_fmt(t)} s does not increase (previous waypoint, line "
                                f"{lines[-1]}: t = {c_fmt(times[-1])} s)")
            else:
                times.append(t)
                poses.append(vals[1:])
                lines.append(n)
    if problems:
        raise ConfigError(problems)
    if len(times) < 2:
        raise ConfigError([f"{where}: needs at least 2 waypoints (t, x, y, theta per line), found {len(times)}"])
    return times, poses, lines


def c_fmt(v: float) -> str:
    return f"{v:g}"


def _not_number(c: str) -> bool:
    try:
        float(c)
    except ValueError:
        return True
    return False


def pchip_slopes(t: Sequence[float], q: Sequence[float]) -> list[float]:
    """Fritsch–Carlson slopes at the waypoints, zero at both ends (see the module docstring)."""
    n = len(t)
    h = [t[k + 1] - t[k] for k in range(n - 1)]
    delta = [(q[k + 1] - q[k]) / h[k] for k in range(n - 1)]
    d = [0.0] * n
    for k in range(1, n - 1):
        a, b = delta[k - 1], delta[k]
        if a == 0.0 or b == 0.0 or (a > 0.0) != (b > 0.0):
            continue
        w1, w2 = 2.0 * h[k] + h[k - 1], h[k] + 2.0 * h[k - 1]
        d[k] = (w1 + w2) / (w1 / a + w2 / b)
    return d


def _segment_max_rate(h: float, q0: float, q1: float, d0: float, d1: float) -> float:
    """max |dq/dt| of the cubic Hermite segment (its derivative is a quadratic in s = (t − t_k)/h)."""
    delta = (q1 - q0) / h
    # dq/dt(s) = d0 + (6δ − 4d0 − 2d1) s + (3d0 + 3d1 − 6δ) s²
    b, a = 6.0 * delta - 4.0 * d0 - 2.0 * d1, 3.0 * d0 + 3.0 * d1 - 6.0 * delta
    best = max(abs(d0), abs(d1))
    if a != 0.0:
        s = -b / (2.0 * a)
        if 0.0 < s < 1.0:
            best = max(best, abs(d0 + b * s + a * s * s))
    return best


class WaypointPath:
    """x1d(t), ẋ1d(t) through the waypoints of a file (one instance per file; evaluate on plain floats)."""

    def __init__(self, path: str | Path, interpolation: str = "pchip") -> None:
        assert interpolation in INTERPOLATIONS, interpolation
        self.path = Path(path)
        self.interpolation = interpolation
        self.t, poses, self.lines = read_waypoints(self.path)
        self.q = [[p[i] for p in poses] for i in range(3)]  # per axis
        n = len(self.t)
        if interpolation == "pchip":
            self.d = [pchip_slopes(self.t, self.q[i]) for i in range(3)]
        else:
            self.d = [[(qi[k + 1] - qi[k]) / (self.t[k + 1] - self.t[k]) for k in range(n - 1)] for qi in self.q]
        self._k = 0  # segment of the last evaluation (time mostly advances: a bisect only when it jumps)

    def _segment(self, t: float) -> int:
        k = self._k
        ts = self.t
        if not (ts[k] <= t < ts[k + 1]):
            k = min(max(bisect.bisect_right(ts, t) - 1, 0), len(ts) - 2)
            self._k = k
        return k

    def evaluate(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        ts = self.t
        if t <= ts[0] or t >= ts[-1]:  # hold the first / last waypoint
            j = 0 if t <= ts[0] else -1
            return (self.q[0][j], self.q[1][j], self.q[2][j]), (0.0, 0.0, 0.0)
        k = self._segment(t)
        h = ts[k + 1] - ts[k]
        s = (t - ts[k]) / h
        pos = [0.0, 0.0, 0.0]
        vel = [0.0, 0.0, 0.0]
        for i in range(3):
            q0, q1 = self.q[i][k], self.q[i][k + 1]
            if self.interpolation == "linear":
                pos[i] = q0 + (q1 - q0) * s
                vel[i] = self.d[i][k]
                continue
            d0, d1 = self.d[i][k], self.d[i][k + 1]
            s2, s3 = s * s, s * s * s
            # cubic Hermite basis on [0, 1]
            pos[i] = (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * h * d0 + (-2 * s3 + 3 * s2) * q1 \
                + (s3 - s2) * h * d1
            vel[i] = ((6 * s2 - 6 * s) * q0 + (-6 * s2 + 6 * s) * q1) / h + (3 * s2 - 4 * s + 1) * d0 \
                + (3 * s2 - 2 * s) * d1
        return (pos[0], pos[1], pos[2]), (vel[0], vel[1], vel[2])

    def segment_rates(self, i: int) -> list[float]:
        """max |ẋ1d,i| on each segment."""
        ts, q, d = self.t, self.q[i], self.d[i]
        if self.interpolation == "linear":
            return [abs(v) for v in d]
        return [_segment_max_rate(ts[k + 1] - ts[k], q[k], q[k + 1], d[k], d[k + 1]) for k in range(len(ts) - 1)]

    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        A0 = tuple(max(abs(v) for v in self.q[i]) for i in range(3))
        A1 = tuple(max(self.segment_rates(i)) for i in range(3))
        return A0, A1  # type: ignore[return-value]

    def problems(self, kc1: Sequence[float], kc2: Sequence[float],
                 key: str = "reference.waypoints.file") -> list[str]:
        """Waypoints and segments that break |x1d| < k_c1, |ẋ1d| < k_c2 (CONTROL.md §2), by file line."""
        out = []
        where = f"{key}: {self.path}"
        for i in range(3):
            for k, v in enumerate(self.q[i]):
                if abs(v) >= kc1[i]:
                    out.append(f"{where} line {self.lines[k]}: {_AXIS[i]} = {v:g} {_UNIT[i]} is not inside "
                               f"constraints.kc1[{i}] = {kc1[i]:g}")
            for k, r in enumerate(self.segment_rates(i)):
                if r >= kc2[i]:
                    out.append(
                        f"{where} lines {self.lines[k]}-{self.lines[k + 1]}: |d{_AXIS[i]}/dt| reaches {r:.4g} "
                        f"{_RATE[i]} ({self.interpolation}), not below constraints.kc2[{i}] = {kc2[i]:g}: give the "
                        f"segment more time (t {self.t[k]:g} -> {self.t[k + 1]:g} s)")
        return out
