"""Reference trajectories x1d(t), ẋ1d(t) (CONTROL.md §5; circle and lemniscate as extra test paths).

Each reference evaluates on plain floats (:meth:`Reference.evaluate`, the hot path) and knows its bounds
A0 ≥ |x1d|, A1 ≥ |ẋ1d| for the feasibility checks of CONTROL.md §2.

The ``reference:`` section of the configuration is declared here, beside the trajectories it configures
(:class:`ReferenceConfig`; :mod:`firmware_py.config` imports it), and ``reference.kind`` takes its choices from
the registry :data:`REFERENCES`: this module imports only the schema, so the config can import it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from firmware_py.schema import Vec3, param, section

Triple = tuple[float, float, float]


# ---------------------------------------------------------------------------------------------------
# Parameters (the config's reference: section)
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SinusoidConfig:
    """x1d,i(t) = offset_i + amplitude_i sin(frequency_i t + phase_i)."""

    amplitude: Vec3 = param((1.0, 1.5, 0.5), "amplitude per axis", "m, m, rad", ge=0)
    frequency: Vec3 = param((0.2, 0.1, 0.1), "angular frequency per axis", "rad/s", ge=0)
    phase: Vec3 = param((0.0, 0.0, 0.0), "phase per axis", "rad")
    offset: Vec3 = param((0.0, 0.0, 0.0), "offset per axis", "m, m, rad")


@dataclass(frozen=True)
class CircleConfig:
    """x = cx + R cos(ω t + φ), y = cy + R sin(ω t + φ); θ = θ_a sin(ω_θ t)."""

    radius: float = param(0.8, "circle radius R", "m", gt=0)
    omega: float = param(0.15, "angular rate ω along the circle", "rad/s")
    phase: float = param(0.0, "start phase φ", "rad")
    center: tuple[float, ...] = param((0.0, 0.0), "circle centre [cx, cy]", "m")
    heading_amplitude: float = param(0.3, "heading oscillation amplitude θ_a", "rad", ge=0)
    heading_frequency: float = param(0.1, "heading oscillation frequency ω_θ", "rad/s", ge=0)

    def __post_init__(self) -> None:
        if len(self.center) != 2:
            raise ValueError(f"reference.circle.center: expected a list of 2 numbers, got {len(self.center)}")


@dataclass(frozen=True)
class LemniscateConfig:
    """Lemniscate of Gerono: x = cx + a sin(ω t), y = cy + (a/2) sin(2 ω t); θ = θ_a sin(ω_θ t)."""

    size: float = param(1.0, "half-width a of the figure eight", "m", gt=0)
    omega: float = param(0.1, "angular rate ω", "rad/s")
    center: tuple[float, ...] = param((0.0, 0.0), "centre [cx, cy]", "m")
    heading_amplitude: float = param(0.3, "heading oscillation amplitude θ_a", "rad", ge=0)
    heading_frequency: float = param(0.1, "heading oscillation frequency ω_θ", "rad/s", ge=0)

    def __post_init__(self) -> None:
        if len(self.center) != 2:
            raise ValueError(f"reference.lemniscate.center: expected a list of 2 numbers, got {len(self.center)}")


@dataclass(frozen=True)
class WaypointsConfig:
    """Waypoints from a CSV file (t, x, y, θ per line), interpolated; firmware_py/waypoints.py."""

    file: str = param("", "CSV of t [s], x [m], y [m], theta [rad], one waypoint per line (header optional); a "
                      "relative path is relative to the config file")
    interpolation: str = param("pchip", "pchip: C1 shape-preserving cubic (Fritsch–Carlson), ẋ1d continuous, zero "
                               "at both ends; linear: ẋ1d = the segment's slope (steps at the waypoints)",
                               choices=("pchip", "linear"))


# ---------------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------------


class Reference(ABC):
    """A desired trajectory x1d(t) = [x_d, y_d, θ_d]."""

    @abstractmethod
    def evaluate(self, t: float) -> tuple[Triple, Triple]:
        """Return (x1d, ẋ1d) at time t as float triples."""

    @abstractmethod
    def bounds(self) -> tuple[Triple, Triple]:
        """Return (A0, A1): bounds on |x1d| and |ẋ1d| over all t."""

    def problems(self, kc1: Triple, kc2: Triple) -> list[str]:
        """Where this reference breaks |x1d| < kc1, |ẋ1d| < kc2 in terms a user can fix (default: the bounds
        check of the config covers it)."""
        return []

    def evaluate_into(self, t: float, x1d: np.ndarray, x1d_dot: np.ndarray) -> None:
        """Write x1d(t), ẋ1d(t) into preallocated arrays."""
        p, v = self.evaluate(t)
        x1d[0], x1d[1], x1d[2] = p
        x1d_dot[0], x1d_dot[1], x1d_dot[2] = v


class Sinusoid(Reference):
    """x1d,i = offset_i + amplitude_i sin(frequency_i t + phase_i) — the paper's reference."""

    def __init__(self, c: SinusoidConfig) -> None:
        self.a, self.w, self.ph, self.off = c.amplitude, c.frequency, c.phase, c.offset

    def evaluate(self, t: float) -> tuple[Triple, Triple]:
        a, w, ph, off = self.a, self.w, self.ph, self.off
        s0, s1, s2 = w[0] * t + ph[0], w[1] * t + ph[1], w[2] * t + ph[2]
        sin, cos = math.sin, math.cos
        return (
            (off[0] + a[0] * sin(s0), off[1] + a[1] * sin(s1), off[2] + a[2] * sin(s2)),
            (a[0] * w[0] * cos(s0), a[1] * w[1] * cos(s1), a[2] * w[2] * cos(s2)),
        )

    def bounds(self) -> tuple[Triple, Triple]:
        A0 = tuple(abs(o) + abs(a) for o, a in zip(self.off, self.a))
        A1 = tuple(abs(a * w) for a, w in zip(self.a, self.w))
        return A0, A1  # type: ignore[return-value]


class _Heading:
    """θ_d = θ_a sin(ω_θ t) for the planar paths."""

    def __init__(self, amp: float, freq: float) -> None:
        self.ha, self.hw = amp, freq

    def heading(self, t: float) -> tuple[float, float]:
        return self.ha * math.sin(self.hw * t), self.ha * self.hw * math.cos(self.hw * t)


class Circle(Reference, _Heading):
    """x = cx + R cos(ωt + φ), y = cy + R sin(ωt + φ)."""

    def __init__(self, c: CircleConfig) -> None:
        _Heading.__init__(self, c.heading_amplitude, c.heading_frequency)
        self.R, self.w, self.ph = c.radius, c.omega, c.phase
        self.cx, self.cy = c.center

    def evaluate(self, t: float) -> tuple[Triple, Triple]:
        s = self.w * t + self.ph
        R, w = self.R, self.w
        th, thd = self.heading(t)
        return (
            (self.cx + R * math.cos(s), self.cy + R * math.sin(s), th),
            (-R * w * math.sin(s), R * w * math.cos(s), thd),
        )

    def bounds(self) -> tuple[Triple, Triple]:
        return (
            (abs(self.cx) + self.R, abs(self.cy) + self.R, self.ha),
            (self.R * abs(self.w), self.R * abs(self.w), self.ha * self.hw),
        )


class Lemniscate(Reference, _Heading):
    """Gerono's lemniscate: x = cx + a sin(ωt), y = cy + (a/2) sin(2ωt)."""

    def __init__(self, c: LemniscateConfig) -> None:
        _Heading.__init__(self, c.heading_amplitude, c.heading_frequency)
        self.a, self.w = c.size, c.omega
        self.cx, self.cy = c.center

    def evaluate(self, t: float) -> tuple[Triple, Triple]:
        a, w = self.a, self.w
        th, thd = self.heading(t)
        return (
            (self.cx + a * math.sin(w * t), self.cy + 0.5 * a * math.sin(2 * w * t), th),
            (a * w * math.cos(w * t), a * w * math.cos(2 * w * t), thd),
        )

    def bounds(self) -> tuple[Triple, Triple]:
        a, w = self.a, abs(self.w)
        return (abs(self.cx) + a, abs(self.cy) + 0.5 * a, self.ha), (a * w, a * w, self.ha * self.hw)


class Waypoints(Reference):
    """Through the waypoints of a CSV file (t, x, y, θ), PCHIP or linear (firmware_py/waypoints.py)."""

    def __init__(self, c: WaypointsConfig) -> None:
        from firmware_py.waypoints import WaypointPath

        self.path = WaypointPath(c.file, c.interpolation)

    def evaluate(self, t: float) -> tuple[Triple, Triple]:
        return self.path.evaluate(t)

    def bounds(self) -> tuple[Triple, Triple]:
        return self.path.bounds()

    def problems(self, kc1: Triple, kc2: Triple) -> list[str]:
        return self.path.problems(kc1, kc2)


#: name → class; adding a trajectory is one class and one line.
REFERENCES: dict[str, type[Reference]] = {"sinusoid": Sinusoid, "circle": Circle, "lemniscate": Lemniscate,
                                          "waypoints": Waypoints}


@dataclass(frozen=True)
class ReferenceConfig:
    """Desired trajectory x1d(t); `kind` names which of the sub-sections is used."""

    kind: str = param("sinusoid", "trajectory type", choices=tuple(REFERENCES))
    sinusoid: SinusoidConfig = section(SinusoidConfig)
    circle: CircleConfig = section(CircleConfig)
    lemniscate: LemniscateConfig = section(LemniscateConfig)
    waypoints: WaypointsConfig = section(WaypointsConfig)

    def __post_init__(self) -> None:
        if self.kind == "waypoints" and not self.waypoints.file:
            raise ValueError("reference.waypoints.file: required when reference.kind is waypoints")


def make_reference(c: ReferenceConfig) -> Reference:
    """Build the reference named by ``c.kind`` from its sub-section."""
    cls = REFERENCES[c.kind]
    return cls(getattr(c, c.kind))  # type: ignore[call-arg]
