"""The configuration of omni-dsc: every parameter declared once, with unit, bounds and description.

Load with :func:`load_config` (a YAML file) or :func:`parse_config` (a mapping). Both raise
:class:`~firmware_py.schema.ConfigError` listing every problem with its key path; the CLI prints them and
exits 2. The sections follow CONTROL.md: ``robot`` holds the controller's *nominal* parameters (no friction:
the network learns it), ``plant`` the *true* robot used by the simulator and the HIL plant, which the
controller never sees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from drivers.bus import BUS_INTERFACES
from drivers.registry import PROTOCOLS
from firmware_py.model import RobotParams
from firmware_py.reference import (  # the reference owns its parameters (re-exported here)
    CircleConfig,
    LemniscateConfig,
    ReferenceConfig,
    SinusoidConfig,
    WaypointsConfig,
    make_reference,
)
from firmware_py.safety import SafetyConfig, safety_problems
from firmware_py.schema import ConfigError, Vec3, param, parse_section, read_yaml_mapping, section
from firmware_py.timing import CLOCKS

__all__ = [
    "CircleConfig",
    "Config",
    "ConfigError",
    "LemniscateConfig",
    "ReferenceConfig",
    "SinusoidConfig",
    "WaypointsConfig",
    "feasibility_problems",
    "load_config",
    "parse_config",
]


@dataclass(frozen=True)
class RobotConfig:
    """Nominal robot parameters the controller uses (CONTROL.md §1). Friction is not here: the NN learns it."""

    m: float = param(10.0, "body mass", "kg", gt=0)
    Iv: float = param(20.0, "body moment of inertia about z", "kg·m²", gt=0)
    Iw: float = param(0.10, "wheel + rotor inertia", "kg·m²", gt=0)
    r: float = param(0.10, "wheel radius", "m", gt=0)
    L: float = param(0.50, "centre-to-wheel distance", "m", gt=0)
    k: float = param(1.0, "wheel torque gain", "", gt=0)

    def params(self) -> RobotParams:
        """Nominal RobotParams (c = 0: the controller does not use friction)."""
        return RobotParams(m=self.m, Iv=self.Iv, Iw=self.Iw, r=self.r, L=self.L, c=0.0, k=self.k)


@dataclass(frozen=True)
class DisturbanceConfig:
    """Input disturbance torque per wheel, τ_d,i(t) = amplitude_i sin(frequency_i t + phase_i) (eq. 3)."""

    amplitude: Vec3 = param((0.01, 0.02, 0.5), "disturbance amplitude per wheel", "N·m", ge=0)
    frequency: Vec3 = param((0.1, 0.2, 0.03), "disturbance angular frequency per wheel", "rad/s", ge=0)
    phase: Vec3 = param((0.0, 0.0, 0.0), "disturbance phase per wheel", "rad")


@dataclass(frozen=True)
class PlantConfig:
    """The true robot (simulator / HIL plant): parameters the controller does not know."""

    m: float = param(10.0, "true body mass", "kg", gt=0)
    Iv: float = param(20.0, "true body moment of inertia", "kg·m²", gt=0)
    Iw: float = param(0.10, "true wheel + rotor inertia", "kg·m²", gt=0)
    r: float = param(0.10, "true wheel radius", "m", gt=0)
    L: float = param(0.50, "true centre-to-wheel distance", "m", gt=0)
    c: float = param(0.01, "true viscous wheel friction (unknown to the controller)", "N·m·s", ge=0)
    k: float = param(1.0, "true wheel torque gain", "", gt=0)
    disturbance: DisturbanceConfig = section(DisturbanceConfig)
    substeps: int = param(1, "RK4 steps of the plant per control period (zero-order hold)", "", ge=1, le=1000)

    def params(self) -> RobotParams:
        return RobotParams(m=self.m, Iv=self.Iv, Iw=self.Iw, r=self.r, L=self.L, c=self.c, k=self.k)


@dataclass(frozen=True)
class InitialConfig:
    """Initial state of the robot."""

    x1: Vec3 = param((0.3, 0.45, -0.4), "initial pose q(0) = [x, y, θ]", "m, m, rad")
    x2: Vec3 = param((0.15, 0.15, 0.10), "initial velocity q̇(0) = [vx, vy, ω]", "m/s, m/s, rad/s")


@dataclass(frozen=True)
class ConstraintsConfig:
    """State constraints |x1| < kc1, |x2| < kc2 and input saturation −tau_min ≤ τ ≤ tau_max (eq. 7–8)."""

    kc1: Vec3 = param((1.5, 2.0, 1.0), "bound on |x|, |y|, |θ|", "m, m, rad", gt=0)
    kc2: Vec3 = param((0.3, 0.25, 0.15), "bound on |vx|, |vy|, |ω|", "m/s, m/s, rad/s", gt=0)
    tau_max: Vec3 = param((1.0, 1.0, 1.0), "upper wheel torque limit", "N·m", gt=0)
    tau_min: Vec3 = param((1.0, 1.0, 1.0), "magnitude of the lower wheel torque limit (τ ≥ −tau_min)", "N·m", gt=0)


@dataclass(frozen=True)
class DifferentiatorConfig:
    """Levant second-order sliding-mode differentiator (eq. 19)."""

    lambda1: float = param(2.0, "gain λ1 of the |e|^½ term", "", gt=0)
    lambda2: float = param(1.5, "gain λ2 of the sign term", "", gt=0)
    alpha_ddot_bound: float = param(0.5, "C: assumed bound on |α̈| for the gain condition", "1/s² units", gt=0)
    substeps: int = param(10, "explicit Euler sub-steps per control period", "", ge=1, le=1000)


@dataclass(frozen=True)
class NetworkConfig:
    """RBF network F̂ = Ŵᵀ S(x2) and its σ-modified adaptive law (eq. 16–18, 29)."""

    n_centres: int = param(10, "number of Gaussian nodes N", "", ge=1, le=1000)
    eta: float = param(4.0, "width η of the Gaussians", "", gt=0)
    centre_min: float = param(-1.0, "first centre c_1 (μ_j = c_j [1, 1, 1])", "")
    centre_max: float = param(1.0, "last centre c_N", "")
    Gamma: float = param(1.0, "adaptation gain Γ", "", gt=0)
    sigma: float = param(0.2, "σ-modification leakage σ", "", ge=0)


@dataclass(frozen=True)
class RobustConfig:
    """Adaptive robust term ρ̂ tanh(s/ε) (eq. 26, 29)."""

    gamma_rho: float = param(1.0, "adaptation gain γ_ρ", "", ge=0)
    sigma_rho: float = param(0.2, "σ-modification leakage σ_ρ", "", ge=0)
    rho0: float = param(0.0, "initial ρ̂", "", ge=0)


@dataclass(frozen=True)
class AdaptationConfig:
    """Noise-robust modification of the adaptive laws (eq. 29): a departure from the paper (CONTROL.md §7).

    With ``dead_zone`` on, inside the noise band |s_i| ≤ δ_i = n_sigma · σ_v,i / kb2_i² (the velocity barrier
    amplifies the velocity noise σ_v by 1/kb2²) the weights Ŵ_i are frozen, and ρ̂ is driven by the dead-zoned
    s̃_i = s_i − δ_i sat(s_i/δ_i) instead of s_i. ``rho_max`` projects ρ̂ onto [0, rho_max]. Both off: the paper's law.
    """

    dead_zone: bool = param(False, "dead zone on s in the adaptive laws of eq. 29 (Ŵ_i frozen while |s_i| ≤ δ_i, "
                            "ρ̂ driven by s̃ = s − δ sat(s/δ)); off: the paper's law")
    n_sigma: float = param(3.0, "half-width of the band in noise σ: δ_i = n_sigma · σ_v,i / kb2_i²", "", ge=0)
    velocity_sigma: Vec3 | None = param(None, "σ_v of the measured velocity the band is sized to; null: the "
                                        "estimator's steady-state Kalman σ (estimator, motors, sim.Ts)",
                                        "m/s, m/s, rad/s", gt=0)
    rho_max: float | None = param(None, "projection of ρ̂ onto [0, rho_max]; null: none (the paper's law)", "", gt=0)


@dataclass(frozen=True)
class DSCConfig:
    """Gains of the dynamic-surface controllers: blf-dsc (eq. 26) and quadratic-dsc (eq. 47) share them."""

    k1: Vec3 = param((0.1, 0.1, 0.1), "step-1 gain K1 (α = ẋ1d − K1 z1)", "1/s", gt=0)
    k2: Vec3 = param((0.5, 0.5, 0.5), "step-2 gain k2", "1/s", gt=0)
    k3: Vec3 = param((0.5, 0.5, 0.5), "anti-windup gain k3 on λ", "", ge=0)
    K_lambda: float = param(1.0, "decay K_λ of the auxiliary system (must be > ½ + k3²)", "1/s", gt=0)
    half_s_gain: float = param(0.5, "coefficient of the −½ s term of eq. 26", "", ge=0)
    eps: float = param(0.05, "width ε of tanh(s/ε) in the robust term", "", gt=0)
    kb1: Vec3 = param((0.5, 0.5, 0.5), "barrier on |z1| (≤ kc1 − A0)", "m, m, rad", gt=0)
    kb2: Vec3 = param((0.1, 0.1, 0.1), "barrier on |z2|", "m/s, m/s, rad/s", gt=0)
    differentiator: DifferentiatorConfig = section(DifferentiatorConfig)
    network: NetworkConfig = section(NetworkConfig)
    robust: RobustConfig = section(RobustConfig)
    adaptation: AdaptationConfig = section(AdaptationConfig)


@dataclass(frozen=True)
class PDConfig:
    """PD comparison controller (after Watanabe 1998): τ = G⁻¹ [Kp (x1d − x1) + Kd (ẋ1d − x2)]."""

    Kp: Vec3 = param((20.0, 20.0, 20.0), "proportional gain", "1/s²", ge=0)
    Kd: Vec3 = param((6.0, 6.0, 6.0), "derivative gain", "1/s", ge=0)


@dataclass(frozen=True)
class SimConfig:
    """Numerical simulation and control period."""

    horizon: float = param(50.0, "run length", "s", gt=0, le=86400)
    Ts: float = param(0.001, "control period of every loop: sim, HIL, robot (zero-order hold)", "s", gt=0, le=1.0)
    trace_every: int = param(10, "write every n-th step to trace.csv (metrics use every step)", "", ge=1)


@dataclass(frozen=True)
class MetricsConfig:
    """What the run metrics cover (metrics.json)."""

    transient_s: float = param(10.0, "the effort block (torque rms, Σ|Δτ| per second, time at the limits, final ρ̂) "
                               "leaves out t < transient_s", "s", ge=0)


def _check_drives(name: str, node_ids: tuple[int, ...], direction: tuple[int, ...]) -> None:
    from drivers.protocol import protocol_class  # the protocol module owns the range of its node ids

    if len(node_ids) != 3 or len(set(node_ids)) != 3:
        raise ValueError(f"motors.{name}.node_ids: expected 3 distinct node ids, got {list(node_ids)}")
    proto = protocol_class(name)
    for i, n in enumerate(node_ids):
        problem = proto.node_id_problem(n)
        if problem:
            raise ValueError(f"motors.{name}.node_ids[{i}]: {problem}")
    if len(direction) != 3 or any(d not in (1, -1) for d in direction):
        raise ValueError(f"motors.{name}.direction: expected three values of +1 or −1, got {list(direction)}")


@dataclass(frozen=True)
class ODriveDrivesConfig:
    """Three ODrive axes (CANSimple), one per wheel."""

    node_ids: tuple[int, ...] = param((0, 1, 2), "axis node id per wheel (axis.config.can.node_id, 0..63)")
    gear_ratio: Vec3 = param((1.0, 1.0, 1.0), "motor revolutions per wheel revolution", "", gt=0)
    direction: tuple[int, ...] = param((1, 1, 1), "+1 or −1 per wheel (motor sense vs wheel sense)")
    torque_constant: Vec3 = param((0.04, 0.04, 0.04), "motor torque per ampere (information only: ODrive takes "
                                  "torque commands)", "N·m/A", gt=0)

    def __post_init__(self) -> None:
        _check_drives("odrive", self.node_ids, self.direction)


@dataclass(frozen=True)
class DJIDrivesConfig:
    """Three DJI C620 ESCs with M3508 motors (current commands), one per wheel."""

    node_ids: tuple[int, ...] = param((1, 2, 3), "ESC id per wheel (1..8)")
    gear_ratio: Vec3 = param((3591 / 187,) * 3, "M3508 gearbox: rotor revolutions per wheel revolution", "", gt=0)
    direction: tuple[int, ...] = param((1, 1, 1), "+1 or −1 per wheel (motor sense vs wheel sense)")
    torque_constant: Vec3 = param((0.3 / (3591 / 187),) * 3, "rotor torque per ampere (M3508: 0.3 N·m/A at the "
                                  "gearbox output)", "N·m/A", gt=0)

    def __post_init__(self) -> None:
        _check_drives("dji", self.node_ids, self.direction)


#: the default plausibility limit on a reported wheel speed, as a multiple of the fastest wheel speed the
#: velocity bounds allow (see :func:`wheel_speed_limit`)
WHEEL_SPEED_HEADROOM = 10.0


@dataclass(frozen=True)
class MotorsConfig:
    """The wheel drives on the CAN bus; ``protocol`` names which sub-section is used."""

    protocol: str = param("odrive", "motor-driver protocol", choices=tuple(PROTOCOLS))
    odrive: ODriveDrivesConfig = section(ODriveDrivesConfig)
    dji: DJIDrivesConfig = section(DJIDrivesConfig)
    max_wheel_speed: float | None = param(
        None, "plausibility limit: feedback reporting a faster wheel is rejected (value out of range) and counted; "
        "null: 10 × the fastest wheel speed the velocity bounds allow, 10 (√(kc2[0]² + kc2[1]²) + L kc2[2]) / r",
        "rad/s", gt=0)

    def drives(self) -> ODriveDrivesConfig | DJIDrivesConfig:
        """The sub-section of the selected protocol."""
        return getattr(self, self.protocol)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class BusConfig:
    """The CAN bus (python-can interface)."""

    interface: str = param("virtual", "python-can interface (any of python-can's names: socketcan on the robot, "
                           "virtual/socketcand in HIL, pcan, slcan, kvaser, gs_usb…), or from-can-config: interface, "
                           "channel and bitrate from python-can's own configuration (~/can.conf, CAN_INTERFACE, "
                           "CAN_CHANNEL)", choices=BUS_INTERFACES)
    channel: str = param("vcan0", "interface channel (can0 on the robot; vcan0 or a virtual bus name in HIL; "
                         "PCAN_USBBUS1 for pcan, /dev/ttyACM0 for slcan…)")
    bitrate: int = param(1_000_000, "bit rate: set on the adapter by interfaces that own it (pcan, kvaser, slcan…); "
                         "socketcan: the link's (ip link), used for bus-load figures", "bit/s", gt=0)
    host: str = param("127.0.0.1", "socketcand hub address (loopback only)")
    port: int = param(29536, "socketcand hub TCP port (0: pick a free one)", "", ge=0, le=65535)


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate control loop (period: sim.Ts)."""

    clock: str = param("lockstep", "lockstep: wait for the plant each cycle; realtime: wall-clock deadlines",
                       choices=CLOCKS)
    lockstep_timeout_s: float = param(0.5, "lockstep across processes: longest wait for a cycle's feedback", "s",
                                      gt=0)
    spin_s: float = param(0.0002, "realtime: busy-wait before each deadline", "s", ge=0, le=0.01)
    sched_fifo: bool = param(True, "realtime (omr run, omr hil --clock realtime): SCHED_FIFO for the loop, and one "
                             "priority below for the HIL plant; needs root or CAP_SYS_NICE, else one warning line "
                             "and the run goes on")
    priority: int = param(50, "SCHED_FIFO priority", "", ge=1, le=99)
    mlockall: bool = param(False, "realtime: lock all memory (mlockall)")
    cpus: tuple[int, ...] = param((), "realtime: CPU affinity (empty: unchanged)")
    gc_freeze: bool = param(True, "freeze and disable the garbage collector while running")
    telemetry_rows: int = param(200_000, "rows of the in-memory telemetry ring", "", ge=100)


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter per wheel (filterpy's equations, in place) and odometry."""

    encoder_cpr: int = param(8192, "encoder counts per motor revolution", "", ge=1)
    angle_sigma: float = param(0.0, "std of a wheel-angle reading; 0: the encoder's quantisation (2π/cpr/N)/√12, "
                               "and with loop.clock realtime also ω_max·timing_sigma_s (ω_max: the wheel speed at "
                               "the constraints.kc2 bounds)", "rad", ge=0)
    timing_sigma_s: float = param(0.0005, "realtime: std of when a reading was taken, as the loop knows it (bus "
                                  "timestamp against sampling): an angle error of ω·this", "s", ge=0, le=0.1)
    speed_sigma: float = param(0.05, "std of a speed measurement", "rad/s", gt=0)
    accel_psd: float = param(2.0, "process noise: white wheel-acceleration PSD", "(rad/s²)²/Hz", gt=0)
    use_speed: bool = param(True, "fuse the drive's reported speed as a measurement alongside the angle; false: the "
                            "angle only (and, in a realtime loop, a reading's angle is carried to the loop's time "
                            "with the filter's speed instead of the reported one)")


@dataclass(frozen=True)
class HILConfig:
    """The plant simulator's motor-driver emulation (what a real driver would do on the bus)."""

    encoder_rate_hz: float = param(1000.0, "ODrive cyclic Get_Encoder_Estimates rate (realtime plant)", "Hz", gt=0)
    heartbeat_rate_hz: float = param(10.0, "ODrive heartbeat rate", "Hz", gt=0)
    watchdog_timeout_s: float = param(0.1, "driver watchdog: no command for this long → idle / zero current",
                                      "s", ge=0)
    pos_noise_counts: float = param(0.0, "encoder angle noise std, before quantisation (ODrive: encoder counts, "
                                    "estimator.encoder_cpr per motor rev; DJI: C620 angle counts, 8192 per rotor rev)",
                                    "counts", ge=0)
    vel_noise: float = param(0.0, "speed measurement noise std of the motor (DJI: sent ×60 in rpm, before rounding)",
                             "rev/s", ge=0)
    seed: int = param(1, "random seed of noise and faults", "", ge=0)
    plant_with_loop: bool = param(False, "realtime in-process plant: its thread on the loop's CPU (loop.cpus, or the "
                                  "last CPU the process may use; both pinned for the run): a stall of that CPU then "
                                  "stalls both and is credited as the loop's own gap, at the cost of sharing it")
    pin_threads: bool = param(True, "realtime in-process plant on its own CPU (plant_with_loop false): the loop "
                              "pinned to loop.cpus (or the last CPU the process may use), the plant's thread to the "
                              "other CPUs, so that neither migrates onto the other's caches; no effect on one CPU")
    switch_interval_s: float = param(0.0005, "realtime in-process plant: sys.setswitchinterval while the loop runs "
                                     "(the longest a thread waits for the GIL held by the other)", "s", gt=0, le=0.1)
    virtual_bus: str = param(
        "inproc",
        "--bus virtual transport: inproc (hil/inproc_bus.py: preallocated frames, no copy per receiver, the CAN "
        "log recorded in a ring) or python-can (its virtual bus: a deep copy per frame and receiver, a log bus)",
        choices=("inproc", "python-can"),
    )


@dataclass(frozen=True)
class LimitsConfig:
    """What a run may ask of the machine (checked by check-config and before every run allocates)."""

    memory_mb: int = param(4096, "largest memory a run may plan to use (estimate: firmware_py.resources); the "
                           "machine's available memory is checked as well", "MiB", ge=16)


@dataclass(frozen=True)
class Config:
    """Root of the configuration file."""

    robot: RobotConfig = section(RobotConfig)
    plant: PlantConfig = section(PlantConfig)
    initial: InitialConfig = section(InitialConfig)
    reference: ReferenceConfig = section(ReferenceConfig)
    constraints: ConstraintsConfig = section(ConstraintsConfig)
    dsc: DSCConfig = section(DSCConfig)
    pd: PDConfig = section(PDConfig)
    sim: SimConfig = section(SimConfig)
    metrics: MetricsConfig = section(MetricsConfig)
    motors: MotorsConfig = section(MotorsConfig)
    bus: BusConfig = section(BusConfig)
    loop: LoopConfig = section(LoopConfig)
    estimator: EstimatorConfig = section(EstimatorConfig)
    hil: HILConfig = section(HILConfig)
    safety: SafetyConfig = section(SafetyConfig)
    limits: LimitsConfig = section(LimitsConfig)
    source: str = field(default="<defaults>", metadata={"doc": "where the config came from", "internal": True})


def _feasibility(cfg: Config) -> list[str]:
    """Cross-field conditions of CONTROL.md §2–3; each problem names the keys involved."""
    from firmware_py.blocks.differentiator import gain_condition_ok, min_lambda1

    problems: list[str] = []
    ref = make_reference(cfg.reference)
    A0, A1 = ref.bounds()
    c, d = cfg.constraints, cfg.dsc
    problems += ref.problems(c.kc1, c.kc2)  # a reference's own per-point checks (waypoint file lines)
    for i, ax in enumerate(("x", "y", "theta")):
        if c.kc1[i] <= A0[i]:
            problems.append(
                f"constraints.kc1[{i}]: {c.kc1[i]:g} must exceed the reference bound A0[{i}] = {A0[i]:g} ({ax})"
            )
        if c.kc2[i] <= A1[i]:
            problems.append(
                f"constraints.kc2[{i}]: {c.kc2[i]:g} must exceed the reference rate bound A1[{i}] = {A1[i]:g}"
            )
        if d.kb1[i] > c.kc1[i] - A0[i] + 1e-12:
            problems.append(
                f"dsc.kb1[{i}]: {d.kb1[i]:g} must be ≤ kc1 − A0 = {c.kc1[i] - A0[i]:g} "
                "so that |z1| < kb1 keeps |x1| < kc1"
            )
        k3 = d.k3[i]
        if d.K_lambda <= 0.5 + k3 * k3:
            problems.append(
                f"dsc.K_lambda: {d.K_lambda:g} must be > ½ + k3² = {0.5 + k3 * k3:g} (dsc.k3[{i}] = {k3:g})"
            )
    diff = d.differentiator
    if not gain_condition_ok(diff.lambda1, diff.lambda2, diff.alpha_ddot_bound):
        if diff.lambda2 <= diff.alpha_ddot_bound:
            problems.append(
                f"dsc.differentiator.lambda2: {diff.lambda2:g} must exceed alpha_ddot_bound C = "
                f"{diff.alpha_ddot_bound:g}"
            )
        else:
            problems.append(
                f"dsc.differentiator.lambda1: {diff.lambda1:g} is below the gain condition "
                f"λ1² ≥ 4C(λ2 + C)/(λ2 − C): need λ1 ≥ {min_lambda1(diff.lambda2, diff.alpha_ddot_bound):.4g}"
            )
    if d.network.centre_max < d.network.centre_min:
        problems.append("dsc.network.centre_max: must be ≥ centre_min")
    # initial errors inside the barriers (eq. 26 needs |z1(0)| < kb1, |z2(0)| < kb2)
    xd, vd = ref.evaluate(0.0)
    for i in range(3):
        z1 = cfg.initial.x1[i] - xd[i]
        alpha = vd[i] - d.k1[i] * z1  # eq. 11
        z2 = cfg.initial.x2[i] - alpha
        if abs(z1) >= d.kb1[i]:
            problems.append(f"initial.x1[{i}]: |z1(0)| = {abs(z1):.4g} must be < dsc.kb1[{i}] = {d.kb1[i]:g}")
        if abs(z2) >= d.kb2[i]:
            problems.append(f"initial.x2[{i}]: |z2(0)| = {abs(z2):.4g} must be < dsc.kb2[{i}] = {d.kb2[i]:g}")
        if abs(cfg.initial.x1[i]) >= c.kc1[i]:
            problems.append(f"initial.x1[{i}]: {cfg.initial.x1[i]:g} is outside the bound kc1 = {c.kc1[i]:g}")
        if abs(cfg.initial.x2[i]) >= c.kc2[i]:
            problems.append(f"initial.x2[{i}]: {cfg.initial.x2[i]:g} is outside the bound kc2 = {c.kc2[i]:g}")
    problems += safety_problems(cfg.safety, cfg.sim.Ts)
    if cfg.sim.Ts * 10 > cfg.sim.horizon:
        problems.append(f"sim.horizon: {cfg.sim.horizon:g} s is shorter than 10 control periods")
    return problems


def warnings_for(cfg: Config) -> list[str]:
    """Conditions that are allowed but worth telling the user (e.g. kb2 above the conservative bound)."""
    _A0, A1 = make_reference(cfg.reference).bounds()
    out = []
    c, d = cfg.constraints, cfg.dsc
    for i in range(3):
        kb2_safe = c.kc2[i] - (A1[i] + d.k1[i] * d.kb1[i])
        if d.kb2[i] > kb2_safe + 1e-12:
            out.append(
                f"dsc.kb2[{i}] = {d.kb2[i]:g} exceeds the conservative bound kc2 − (A1 + k1 kb1) = {kb2_safe:.4g} "
                "(allowed, CONTROL.md §2 / Remark 3: |x2| < kc2 is then not guaranteed by the barrier alone; "
                "the safety supervisor still enforces it)"
            )
    return out


def wheel_speed_limit(cfg: Config) -> float:
    """Plausibility limit on a reported wheel speed [rad/s]: ``motors.max_wheel_speed``, or by default
    :data:`WHEEL_SPEED_HEADROOM` × the fastest wheel speed the velocity bounds allow.

    A wheel's speed is (−sin(θ+aᵢ) vx + cos(θ+aᵢ) vy + L ω) / r (CONTROL.md §1), at most
    (√(vx² + vy²) + L |ω|) / r; with |vx|, |vy|, |ω| < kc2 that is (√(kc2[0]² + kc2[1]²) + L kc2[2]) / r
    (4.65 rad/s for the defaults). Ten times that leaves room for a slipping or lifted wheel (the safety
    supervisor stops the robot long before) and still rejects what no drive can report (2e39 rad/s).
    """
    if cfg.motors.max_wheel_speed is not None:
        return cfg.motors.max_wheel_speed
    kc2 = cfg.constraints.kc2
    r, L = cfg.robot.r, cfg.robot.L
    return WHEEL_SPEED_HEADROOM * (math.hypot(kc2[0], kc2[1]) + L * kc2[2]) / r


def feasibility_problems(cfg: Config) -> list[str]:
    """Public name of the CONTROL.md §3 checks."""
    return _feasibility(cfg)


def parse_config(data: Any, source: str = "<mapping>") -> Config:
    """Validate a mapping (parsed YAML) and return the typed Config, or raise ConfigError."""
    problems: list[str] = []
    cfg = parse_section(Config, data, "", problems)
    if problems or cfg is None:
        raise ConfigError(problems or ["the top level: invalid configuration"], source=source)
    cfg = _replace_source(cfg, source)
    cfg = _resolve_files(cfg, source)
    problems = _feasibility(cfg)
    if problems:
        raise ConfigError(problems, source=source)
    return cfg


def _resolve_files(cfg: Config, source: str) -> Config:
    """Files named in the config, relative to the config file's folder (absolute afterwards)."""
    from dataclasses import replace

    wp = cfg.reference.waypoints
    if not wp.file:
        return cfg
    src = Path(source)
    base = src.parent if src.is_file() else Path.cwd()
    f = Path(wp.file).expanduser()
    f = f if f.is_absolute() else (base / f).resolve()
    return replace(cfg, reference=replace(cfg.reference, waypoints=replace(wp, file=str(f))))


def _replace_source(cfg: Config, source: str) -> Config:
    from dataclasses import replace

    return replace(cfg, source=source)


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a YAML config file (``None``: the embedded default, :func:`default_config_path`)."""
    if path is None:
        path = default_config_path()
    path = Path(path)
    data = read_yaml_mapping(path, "config file")
    return parse_config(data, source=str(path))


#: the file under config/ that is the embedded default (``omr sim`` without --config): the paper scenario tuned for
#: measured signals; config/paper.yaml keeps the paper's own law and gains
DEFAULT_CONFIG_NAME = "default.yaml"


def shipped_config(name: str) -> Path:
    """A file shipped under ``config/`` (e.g. ``paper.yaml``, ``faults/bus-silence.yaml``).

    One lookup for every layout: an installed wheel carries ``config/`` as ``firmware_py/configs/`` (the package
    ``firmware_py.configs``, pyproject.toml); a source checkout or an editable install has ``config/`` beside
    the packages.
    """
    here = Path(__file__).resolve().parent
    candidates = [here / "configs" / name, here.parent / "config" / name]
    for cand in candidates:
        if cand.is_file():
            return cand
    raise ConfigError([f"config/{name} not found in this installation ({', '.join(map(str, candidates))}): "
                       "pass --config FILE"])


def default_config_path() -> Path:
    """The embedded default (``DEFAULT_CONFIG_NAME`` under config/, in a checkout or in the installed wheel)."""
    return shipped_config(DEFAULT_CONFIG_NAME)


def to_dict(obj: Any) -> Any:
    """A config (or section) as plain YAML-able data."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj) if f.name != "source"}
    if isinstance(obj, tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, float) and math.isfinite(obj):
        return obj
    return obj
