"""Property tests (hypothesis) of issue #4 that the per-module test files do not already cover.

Already covered elsewhere (not repeated here):

* every codec's ``decode`` on arbitrary ids/flags and 0–8-byte payloads returns a reject code, never raises:
  ``tests/test_drivers_odrive.py::test_decode_never_raises``, ``tests/test_drivers_dji.py::test_decode_never_raises``;
* the fault-scenario loader raises only ConfigError: ``tests/test_faults.py::test_*loader_raises_only_config_error``;
* ``SafetySupervisor.clamp`` on arbitrary floats and limits:
  ``tests/test_safety.py::test_clamp_never_exceeds_the_limits``.

Added here:

* the same "never raises, rejects" property one level up, through :class:`drivers.motor_group.MotorGroup` on a
  python-can virtual bus (what the loop actually calls), plus the encode side (any float torque → a frame
  within the limit);
* the config loader: ``parse_config`` on mutated paper configs and ``load_config`` on arbitrary YAML text
  written to a file raise nothing but ConfigError;
* the clamp behind each real controller: for any measured state (NaN, ±Inf, huge) and time, controller step →
  supervisor clamp never puts |τ| above ``constraints.tau_max`` / ``tau_min`` (1 N·m in the paper config).
"""

from __future__ import annotations

import copy
import math
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import dji
from drivers import odrive as od
from drivers.bus import open_bus
from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_REASONS, get_protocol
from drivers.wheel import WheelConfig
from firmware_py.config import Config, ConfigError, load_config, parse_config
from firmware_py.controllers import make_controller
from firmware_py.safety import SafetySupervisor
from firmware_py.schema import walk

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"
PAPER_DICT = yaml.safe_load(PAPER.read_text(encoding="utf-8"))
#: every YAML key path of the config schema ("robot.m", "dsc.network.eta", ...), 100+ of them
KEY_PATHS = sorted(p for p, _, _ in walk(Config))
SECTIONS = sorted({p.split(".")[0] for p in KEY_PATHS})

# --------------------------------------------------------------------------------------------------
# codecs through the motor group: arbitrary frames are rejected and counted, never raise
# --------------------------------------------------------------------------------------------------

ODRIVE_WHEELS = [WheelConfig(n, g, d) for n, g, d in zip((0, 1, 2), (2.0, 5.0, 1.0), (1, -1, 1), strict=True)]
DJI_WHEELS = [WheelConfig(n, g, d, 0.02) for n, g, d in zip((1, 2, 3), (2.0, 5.0, 1.0), (1, -1, 1), strict=True)]

frames = st.lists(
    st.tuples(
        # ids near the protocols' own (ODrive node 0..3 × cmd, DJI 0x200..0x20F) half of the time
        st.one_of(st.integers(0, 0x7F), st.integers(0x1F8, 0x210), st.integers(0, 0x7FF)),
        st.binary(min_size=0, max_size=8),
    ),
    min_size=1,
    max_size=30,
)


@pytest.fixture(scope="module", params=["odrive", "dji"])
def group_on_bus(request):
    """(protocol name, MotorGroup on the robot side, a sender bus on the same virtual channel)."""
    channel = f"prop-{uuid.uuid4().hex}"
    with open_bus("virtual", channel) as robot, open_bus("virtual", channel) as other:
        wheels = ODRIVE_WHEELS if request.param == "odrive" else DJI_WHEELS
        yield request.param, MotorGroup(robot, get_protocol(request.param), wheels), other


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=frames)
def test_motor_group_never_raises_and_counts_every_frame(group_on_bus, batch) -> None:
    _, group, other = group_on_bus
    group.reset_counters()
    for arb, data in batch:
        other.send(can.Message(arbitration_id=arb, is_extended_id=False, data=data, dlc=len(data)))
    n = 0
    while group.poll(0.0) is not None:
        n += 1
    # every frame sent was read and either accepted (a wheel index) or rejected with a counted reason
    assert n == len(batch) == group.rx
    assert 0 <= group.rejected <= group.rx
    assert sum(group.reject_counts) == group.rejected and group.reject_counts[0] == 0
    assert len(group.reject_counts) == len(REJECT_REASONS)
    fb = group.feedback
    for arr in (fb.angle, fb.speed, fb.motor_pos, fb.motor_vel):
        assert np.all(np.isfinite(arr))  # a rejected frame never leaves NaN/Inf in the measurements


torque = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(tau=st.lists(torque, min_size=3, max_size=3))
def test_odrive_torque_frames_are_finite_and_encodable(tau: list[float]) -> None:
    # the codec keeps every command a finite float32 (the torque limit is the supervisor's: issue 8)
    p = get_protocol("odrive")
    p.configure(ODRIVE_WHEELS)
    msgs = p.torque_messages(tau)
    assert len(msgs) == 3
    for v, m in zip(tau, msgs, strict=True):
        assert m.dlc == 8 and len(m.data) == 8
        sent = od.decode_input_torque(m.data)
        assert math.isfinite(sent)
        if math.isfinite(v):
            assert sent == pytest.approx(max(-od.FLOAT32_MAX, min(od.FLOAT32_MAX, v)), rel=2**-23)
        if math.isnan(v):
            assert sent == 0.0  # NaN never reaches a drive
        elif math.isinf(v):
            assert sent == 0.0  # nor does ±Inf (ODriveProtocol.torque_messages: non-finite → 0)


@settings(max_examples=300, deadline=None)
@given(tau=st.lists(torque, min_size=3, max_size=3))
def test_dji_current_frames_stay_in_the_c620_range(tau: list[float]) -> None:
    p = get_protocol("dji")
    p.configure(DJI_WHEELS)
    msgs = p.torque_messages(tau)
    assert len(msgs) == 1 and msgs[0].arbitration_id == 0x200 and len(msgs[0].data) == 8
    raw = dji.decode_command(msgs[0].data)
    # C620: −16384..16384 ↔ −20..20 A (SYSTEM.md); a non-finite demand is sent as 0
    assert all(-16384 <= r <= 16384 for r in raw)
    for v, r in zip(tau, raw[:3], strict=True):
        if not math.isfinite(v):
            assert r == 0


# --------------------------------------------------------------------------------------------------
# the config loader raises only ConfigError
# --------------------------------------------------------------------------------------------------

_SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(-5, 5)
    | st.integers()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.floats(-10, 10)
    | st.text(max_size=8)
    | st.sampled_from(["odrive", "dji", "lockstep", "realtime", "virtual", "socketcan", "sinusoid", "circle"])
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6) | st.integers(), inner, max_size=4),
    max_leaves=12,
)
#: a mutation: (key path, new value) — or delete the key (value = _DELETE)
_DELETE = object()
_mutation = st.tuples(
    st.sampled_from(KEY_PATHS + SECTIONS + ["unknown_section", "robot.unknown_key"]),
    _VALUES | st.just(_DELETE) | st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
)


def _mutate(base: dict[str, Any], mutations: list[tuple[str, Any]]) -> dict[str, Any]:
    d = copy.deepcopy(base)
    for path, value in mutations:
        node: Any = d
        *parents, leaf = path.split(".")
        for k in parents:
            if not isinstance(node, dict):
                break
            node = node.setdefault(k, {})
        else:
            if isinstance(node, dict):
                if value is _DELETE:
                    node.pop(leaf, None)
                else:
                    node[leaf] = value
    return d


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutations=st.lists(_mutation, min_size=1, max_size=4))
def test_parse_config_raises_only_config_error(mutations: list[tuple[str, Any]]) -> None:
    data = _mutate(PAPER_DICT, mutations)
    try:
        cfg = parse_config(data)
    except ConfigError as e:
        # one non-empty line per problem (the CLI prints them and exits 2)
        assert e.problems and all(isinstance(p, str) and p.strip() for p in e.problems)
    else:
        assert isinstance(cfg, Config)


@settings(max_examples=200, deadline=None)
@given(data=st.dictionaries(st.sampled_from(SECTIONS) | st.text(max_size=6), _VALUES, max_size=5))
def test_parse_config_on_arbitrary_sections_raises_only_config_error(data: dict) -> None:
    try:
        parse_config(data)
    except ConfigError as e:
        assert e.problems


def _yaml_text() -> st.SearchStrategy[str]:
    # arbitrary text, YAML-looking fragments (tags, anchors, flow collections, nesting), and dumps of mutated
    # paper configs
    fragments = st.sampled_from([
        "robot:", "  m: ", "sim:\n  Ts: ", "!!python/object:os.system", "&a [*a]", "{", "[", "- ", ": ", "? ",
        "!!binary AAAA", "!!set {a, b}", "2024-01-01", "0x1F", "1e400", ".nan", "-.inf", "~", "\t", "\n", "'",
        '"\\x00"', "---\n", "...\n", "%YAML 1.1\n", "<<: *b", "constraints:\n  kc1: [1, 2]", "\x00", "\ufeff",
    ])
    return st.one_of(
        st.text(max_size=200),
        st.lists(fragments | st.text(max_size=6), max_size=25).map("".join),
        st.lists(_mutation, min_size=1, max_size=3).map(
            lambda ms: yaml.safe_dump(_mutate(PAPER_DICT, [(p, v) for p, v in ms if v is not _DELETE]))
        ),
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=_yaml_text())
def test_load_config_on_arbitrary_yaml_text_raises_only_config_error(tmp_path_factory, text: str) -> None:
    p = tmp_path_factory.mktemp("cfg") / "c.yaml"
    p.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_config(p)
    except ConfigError as e:
        assert e.problems and all(isinstance(s, str) and s for s in e.problems)


# a config file that is not UTF-8 must be a ConfigError too (exit 2), not a UnicodeDecodeError traceback (this
# test found it; fixed in firmware_py.schema's shared YAML reader)
@settings(max_examples=200, deadline=None)
@given(head=_yaml_text(), raw=st.binary(max_size=40))
def test_load_config_on_arbitrary_bytes_raises_only_config_error(tmp_path_factory, head: str, raw: bytes) -> None:
    p = tmp_path_factory.mktemp("cfg") / "c.yaml"
    p.write_bytes(head.encode("utf-8") + raw)
    try:
        load_config(p)
    except ConfigError as e:
        assert e.problems


# --------------------------------------------------------------------------------------------------
# whatever a controller outputs, the clamp keeps |τ| within its limit
# --------------------------------------------------------------------------------------------------

_CFG = load_config(PAPER)
#: paper config: τ ∈ [−tau_min, tau_max] = [−1, 1] N·m per wheel (config/paper.yaml constraints)
TAU_LO = np.array(_CFG.constraints.tau_min)
TAU_HI = np.array(_CFG.constraints.tau_max)
# ±Inf is left to test_controllers_do_not_raise_on_a_non_finite_state below (PD and quadratic-DSC raise on an
# infinite θ, a known bug); NaN and huge values are in
state_value = st.one_of(
    st.floats(-3, 3),  # around the operating range (kc1 ≤ 2, kc2 ≤ 0.3)
    st.floats(allow_nan=True, allow_infinity=False),
    st.sampled_from([0.0, math.nan, 1e300, -1e300, 5e-324]),
)
vec3 = st.lists(state_value, min_size=3, max_size=3)


@pytest.fixture(scope="module", params=["blf-dsc", "quadratic-dsc", "pd"])
def controller(request):
    return make_controller(request.param, _CFG)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(steps=st.lists(st.tuples(st.floats(0, 100), vec3, vec3), min_size=1, max_size=5))
def test_clamp_bounds_every_controller_output(controller, steps) -> None:
    controller.reset()
    c = _CFG.constraints
    sup = SafetySupervisor(_CFG.safety, c.kc1, c.kc2, c.tau_min, c.tau_max)
    sup.startup_check([True] * 3, [True] * 3)
    out = np.zeros(3)
    with np.errstate(all="ignore"):  # overflow in the controller on 1e300 states is not the property here
        for t, x1, x2 in steps:
            tau = controller.step(t, np.array(x1), np.array(x2))
            sup.clamp(tau, out)
            assert np.all(np.isfinite(out)), (controller.name, tau, out)
            assert np.all(out <= TAU_HI) and np.all(out >= -TAU_LO), (controller.name, tau, out)
            if controller.saturating:
                # the BLF-DSC saturates by itself (eq. 7–8): its own output is already within the limits
                assert np.all(np.abs(tau[np.isfinite(tau)]) <= np.maximum(TAU_HI, TAU_LO) + 1e-12)


_NON_FINITE = [(name, arr, i, bad) for name in ("blf-dsc", "quadratic-dsc", "pd") for arr in ("x1", "x2")
               for i in range(3) for bad in (math.nan, math.inf, -math.inf)]
# found by test_clamp_bounds_every_controller_output: math.sin/cos(θ = ±Inf) raise ValueError; every
# controller now checks θ before G⁻¹(θ) and goes to its safe state instead


@pytest.mark.parametrize(
    ("name", "arr", "i", "bad"),
    _NON_FINITE,
)
def test_controllers_do_not_raise_on_a_non_finite_state(name: str, arr: str, i: int, bad: float) -> None:
    ctrl = make_controller(name, _CFG)
    ctrl.reset()
    x1, x2 = np.array(_CFG.initial.x1), np.array(_CFG.initial.x2)
    (x1 if arr == "x1" else x2)[i] = bad
    c = _CFG.constraints
    sup = SafetySupervisor(_CFG.safety, c.kc1, c.kc2, c.tau_min, c.tau_max)
    sup.startup_check([True] * 3, [True] * 3)
    with np.errstate(all="ignore"):
        tau = ctrl.step(0.0, x1, x2)
    out = sup.clamp(tau, np.zeros(3))
    assert np.all(np.isfinite(out)) and np.all(out <= TAU_HI) and np.all(out >= -TAU_LO)
    # and the supervisor stops the loop on it (CONTROL.md §3: non-finite → safe state)
    assert not sup.check(0.0, [0.0] * 3, [0] * 3, ctrl.breach, ctrl.breach_reason, x1, x2)
    assert sup.stop_reason in ("non_finite", "barrier"), sup.stop_reason
