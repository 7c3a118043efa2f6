"""Fault injection (issue #4): the shipped scenarios load; loss, bursts, latency, silence and wheel dropout do
what they say over many frames with a fixed seed; malformed frames are rejected by the drivers' own decoders
(and never make them raise); events reach the emulator and the plant; bad fault files give ConfigError with
key paths.

Expected numbers: 20 % loss over 30,000 frames has a binomial standard deviation of 0.23 %, so ±1 % is > 4σ;
Poisson bursts at 10 Hz over 20 s: 200 expected, σ ≈ 14.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import dji
from drivers import odrive as od
from drivers.bus import open_bus
from drivers.protocol import REJECT_DLC, REJECT_NODE, REJECT_UNKNOWN_ID, REJECT_VALUE, get_protocol
from drivers.wheel import WheelConfig, WheelFeedback
from firmware_py.config import PlantConfig
from firmware_py.schema import ConfigError
from hil.dji_emulator import DJIEmulator
from hil.faults import (
    MALFORMED_KINDS,
    FaultConfig,
    FaultInjector,
    NoisyEncoderPlant,
    load_faults,
    parse_faults,
)
from hil.odrive_emulator import ODriveEmulator
from hil.plant import RigidBodyPlant

FAULTS_DIR = Path(__file__).resolve().parent.parent / "config" / "faults"
SCENARIOS = (
    "feedback-loss-20",
    "latency-2ms",
    "bus-silence",
    "wheel-dropout",
    "malformed-frames",
    "driver-error",
    "plant-uncertainty",
)
ODRIVE_WHEELS = [WheelConfig(0), WheelConfig(1), WheelConfig(2)]
KT = 0.0156
DJI_WHEELS = [WheelConfig(1, 19.2, 1, KT), WheelConfig(2, 19.2, 1, KT), WheelConfig(3, 19.2, 1, KT)]


def faults(**sections) -> FaultConfig:
    return parse_faults(sections)


def enc(node: int, pos: float = 0.25, vel: float = -1.5) -> can.Message:
    return od.message(node, od.GET_ENCODER_ESTIMATES, od.encode_encoder_estimates(pos, vel))


def hb(node: int, err: int = 0, state: int = 8) -> can.Message:
    return od.message(node, od.HEARTBEAT, od.encode_heartbeat(err, state))


def dji_fb(esc: int) -> can.Message:
    return can.Message(
        arbitration_id=dji.feedback_id(esc), is_extended_id=False, data=dji.encode_feedback(4000, 120, -300, 30)
    )


def odrive_cycle(t: float) -> list[can.Message]:
    """One cycle's outgoing frames of three ODrive axes (encoder every cycle, heartbeat every 100th)."""
    frames = [enc(n) for n in range(3)]
    if round(t * 1000) % 100 == 0:
        frames += [hb(n) for n in range(3)]
    return frames


def pass_through(inj: FaultInjector, frames_at) -> list[tuple[float, float, can.Message]]:
    """(sent at, deliver at, frame) for every frame out of the injector."""
    out = []
    for t, msg in frames_at:
        for when, m in inj.outgoing(msg, t):
            out.append((t, when, m))
    return out


# --------------------------------------------------------------------------------------------------
# the shipped scenarios
# --------------------------------------------------------------------------------------------------


def test_the_seven_scenarios_are_shipped() -> None:
    assert sorted(p.stem for p in FAULTS_DIR.glob("*.yaml")) == sorted(SCENARIOS)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_loads_and_is_commented(name: str) -> None:
    path = FAULTS_DIR / f"{name}.yaml"
    cfg = load_faults(path)
    assert cfg.description
    text = path.read_text(encoding="utf-8")
    for word in ("What:", "When:", "Expected outcome:"):
        assert word in text
    FaultInjector(cfg, seed=1, protocol="odrive", wheels=ODRIVE_WHEELS)  # constructs without complaint


def test_scenario_contents() -> None:
    s = {n: load_faults(FAULTS_DIR / f"{n}.yaml") for n in SCENARIOS}
    assert s["feedback-loss-20"].loss.probability == 0.2 and s["feedback-loss-20"].loss.frames == "feedback"
    assert s["latency-2ms"].latency.delay_s == 0.002
    assert s["bus-silence"].silence.start_s == 5.0 and s["bus-silence"].silence.end_s is None
    assert (s["wheel-dropout"].wheel_dropout.wheel, s["wheel-dropout"].wheel_dropout.start_s) == (2, 5.0)
    m = s["malformed-frames"].malformed
    assert m.rate == 0.05 and m.kinds == tuple(range(len(MALFORMED_KINDS)))
    d = s["driver-error"].driver_error
    assert (d.wheel, d.at_s, d.code) == (1, 5.0, 0x40)
    assert s["plant-uncertainty"].plant.changes() == (("c", 5.0), ("m", 1.2))
    assert s["bus-silence"].expected.stop_reason == "stale_feedback"
    assert s["driver-error"].expected.stop_reason == "driver_error"
    assert s["feedback-loss-20"].expected.outcome == "completes"


def test_no_faults_passes_every_frame_unchanged() -> None:
    inj = FaultInjector(FaultConfig(), protocol="odrive", wheels=ODRIVE_WHEELS)
    for k in range(300):
        t = k * 0.001
        for msg in odrive_cycle(t):
            assert list(inj.outgoing(msg, t)) == [(t, msg)]
    assert inj.counts.dropped == 0 and inj.counts.frames > 900


# --------------------------------------------------------------------------------------------------
# loss, bursts
# --------------------------------------------------------------------------------------------------


def test_random_loss_rate_matches_and_spares_other_frames() -> None:
    inj = FaultInjector(
        faults(loss={"probability": 0.2, "frames": "feedback"}), seed=7, protocol="odrive", wheels=ODRIVE_WHEELS
    )
    sent = {"enc": 0, "hb": 0}
    got = {"enc": 0, "hb": 0}
    for k in range(10_000):
        t = k * 0.001
        for msg in odrive_cycle(t):
            kind = "enc" if msg.arbitration_id & 0x1F == od.GET_ENCODER_ESTIMATES else "hb"
            sent[kind] += 1
            got[kind] += len(list(inj.outgoing(msg, t)))
    assert sent["enc"] == 30_000
    loss = 1.0 - got["enc"] / sent["enc"]
    assert abs(loss - 0.2) < 0.01
    assert got["hb"] == sent["hb"]  # heartbeats are not "feedback"
    assert inj.counts.lost == sent["enc"] - got["enc"]


def test_loss_is_deterministic_for_a_seed() -> None:
    def pattern(seed: int) -> list[int]:
        inj = FaultInjector(faults(loss={"probability": 0.3}), seed=seed)
        return [len(list(inj.outgoing(enc(0), k * 1e-3))) for k in range(2000)]

    assert pattern(3) == pattern(3)
    assert pattern(3) != pattern(4)


def test_enabling_another_fault_does_not_change_the_loss_sequence() -> None:
    def lost(cfg: FaultConfig) -> list[int]:
        inj = FaultInjector(cfg, seed=5)
        return [k for k in range(3000) if not any(m is not None for _, m in inj.outgoing(enc(0), k * 1e-3))]

    a = lost(faults(loss={"probability": 0.1}))
    b = lost(faults(loss={"probability": 0.1}, latency={"delay_s": 0.001, "jitter_s": 0.001}))
    assert a == b


def test_bursts_drop_n_consecutive_frames_at_the_configured_rate() -> None:
    inj = FaultInjector(faults(loss={"burst_rate_hz": 10.0, "burst_length": 6}), seed=11)
    delivered = []
    for k in range(20_000):  # 20 s at 1 kHz, one stream
        delivered.append(bool(list(inj.outgoing(enc(0), k * 1e-3))))
    c = inj.counts
    assert 150 <= c.bursts <= 250
    assert c.burst_lost == pytest.approx(6 * c.bursts, abs=6)
    runs, n = [], 0
    for d in delivered:
        if not d:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    assert runs and all(r % 6 == 0 for r in runs)  # whole bursts (back-to-back bursts merge)


# --------------------------------------------------------------------------------------------------
# latency
# --------------------------------------------------------------------------------------------------


def test_latency_delays_delivery_by_the_configured_time() -> None:
    inj = FaultInjector(faults(latency={"delay_s": 0.002}))
    out = pass_through(inj, [(k * 1e-3, enc(0)) for k in range(100)])
    assert all(when == pytest.approx(t + 0.002) for t, when, _ in out)
    assert inj.counts.delayed == 100


def test_latency_jitter_stays_within_bounds() -> None:
    inj = FaultInjector(faults(latency={"delay_s": 0.001, "jitter_s": 0.0005}), seed=2)
    d = [when - t for t, when, _ in pass_through(inj, [(k * 1e-3, enc(1)) for k in range(5000)])]
    assert min(d) >= 0.001 and max(d) <= 0.0015 + 1e-12
    assert statistics.mean(d) == pytest.approx(0.00125, abs=2e-5)


def test_standalone_queue_pops_in_delivery_order() -> None:
    inj = FaultInjector(faults(latency={"delay_s": 0.002}))
    frames = [enc(n, pos=float(n)) for n in range(3)]
    for i, m in enumerate(frames):
        inj.submit(m, 0.001 * i)
    assert inj.queued == 3
    assert inj.pop_due(0.0019) == []
    assert inj.pop_due(0.002) == [frames[0]]
    assert inj.next_due() == pytest.approx(0.003)
    assert inj.pop_due(1.0) == frames[1:]
    assert inj.queued == 0 and inj.next_due() == math.inf


def test_standalone_queue_is_bounded() -> None:
    inj = FaultInjector(faults(latency={"delay_s": 1.0}), queue_capacity=10)
    for k in range(25):
        inj.submit(enc(0), k * 1e-3)
    assert inj.queued == 10 and inj.counts.queue_overflow == 15


@pytest.fixture
def pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    ch = f"faults-{uuid.uuid4().hex}"
    with open_bus("virtual", ch) as emu_bus, open_bus("virtual", ch) as probe:
        yield emu_bus, probe


class FakePlant:
    def __init__(self) -> None:
        self.angles = [0.1, 0.2, 0.3]
        self.speeds = [1.0, -2.0, 3.0]

    def wheel_angles(self) -> list[float]:
        return self.angles

    def wheel_speeds(self) -> list[float]:
        return self.speeds

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        pass


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_latency_through_the_emulator_hook(pair) -> None:
    bus, probe = pair
    inj = FaultInjector(faults(latency={"delay_s": 0.002, "frames": "feedback"}))
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, frame_hook=inj.hook)
    inj.attach(emu)
    emu.feedback_now(0.0)
    assert _drain(probe) == []
    emu.feedback_now(0.001)
    assert _drain(probe) == []
    emu.tick(0.002)  # the t = 0 frames are due
    got = _drain(probe)
    assert len(got) == 3 and all(m.arbitration_id & 0x1F == od.GET_ENCODER_ESTIMATES for m in got)


# --------------------------------------------------------------------------------------------------
# silence, wheel dropout
# --------------------------------------------------------------------------------------------------


def test_silence_drops_everything_after_t() -> None:
    inj = FaultInjector(faults(silence={"start_s": 5.0}), protocol="odrive", wheels=ODRIVE_WHEELS)
    before = after = 0
    for k in range(10_000):
        t = k * 1e-3
        for msg in odrive_cycle(t):
            n = len(list(inj.outgoing(msg, t)))
            if t < 5.0:
                assert n == 1
                before += 1
            else:
                assert n == 0
                after += 1
    assert inj.counts.silenced == after > 0 and before > 0


def test_silence_window_ends_and_commands_can_be_silenced_too() -> None:
    inj = FaultInjector(faults(silence={"start_s": 1.0, "end_s": 2.0, "commands": True}))
    assert len(list(inj.outgoing(enc(0), 1.5))) == 0
    assert len(list(inj.outgoing(enc(0), 2.0))) == 1
    torque = od.message(0, od.SET_INPUT_TORQUE, od.encode_input_torque(0.0))
    assert inj.incoming(torque, 1.5) is False and inj.incoming(torque, 0.5) is True
    assert inj.counts.commands_silenced == 1


@pytest.mark.parametrize(
    ("name", "wheels", "frames"),
    [
        ("odrive", ODRIVE_WHEELS, lambda t: odrive_cycle(t)),
        ("dji", DJI_WHEELS, lambda t: [dji_fb(e) for e in (1, 2, 3)]),
    ],
)
def test_wheel_dropout_silences_only_that_wheel(name, wheels, frames) -> None:
    inj = FaultInjector(faults(wheel_dropout={"wheel": 2, "start_s": 5.0}), protocol=name, wheels=wheels)
    decoder = get_protocol(name)
    decoder.configure(wheels)
    fb = WheelFeedback(3)
    per_wheel_after = [0, 0, 0]
    for k in range(8000):
        t = k * 1e-3
        for msg in frames(t):
            for _, m in inj.outgoing(msg, t):
                i = decoder.decode(m, fb)
                assert i >= 0
                if t >= 5.0:
                    per_wheel_after[i] += 1
    assert per_wheel_after[2] == 0 and per_wheel_after[0] > 2000 and per_wheel_after[1] > 2000


def test_wheel_dropout_without_protocol_is_refused_loudly() -> None:
    inj = FaultInjector(faults(wheel_dropout={"wheel": 1, "start_s": 0.0}))
    with pytest.raises(RuntimeError, match="attach"):
        inj.outgoing(enc(1), 0.0)


# --------------------------------------------------------------------------------------------------
# malformed frames
# --------------------------------------------------------------------------------------------------


def _category(orig: can.Message, bad: can.Message, code: int) -> str:
    if bad.dlc != orig.dlc or len(bad.data) != len(orig.data):
        assert code == REJECT_DLC
        return "wrong_dlc"
    if bad.arbitration_id != orig.arbitration_id:
        assert code in (REJECT_UNKNOWN_ID, REJECT_NODE)
        return "unknown_id" if code == REJECT_UNKNOWN_ID else "wrong_node"
    assert code == REJECT_VALUE
    return "nan_or_inf"


@pytest.mark.parametrize(
    ("name", "wheels", "frames"),
    [
        ("odrive", ODRIVE_WHEELS, lambda t: odrive_cycle(t)),
        ("dji", DJI_WHEELS, lambda t: [dji_fb(e) for e in (1, 2, 3)]),
    ],
)
def test_malformed_frames_are_rejected_by_the_protocol_decoder(name, wheels, frames) -> None:
    inj = FaultInjector(faults(malformed={"rate": 1.0}), seed=3, protocol=name, wheels=wheels)
    decoder = get_protocol(name)
    decoder.configure(wheels)
    fb = WheelFeedback(3)
    seen: dict[str, int] = {}
    n_bad = 0
    for k in range(1000):
        t = k * 1e-3
        for msg in frames(t):
            orig = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False)
            out = list(inj.outgoing(msg, t))
            assert len(out) == 2  # insert: the real frame, then the malformed one
            assert out[0][1] is msg and bytes(msg.data) == bytes(orig.data)
            assert decoder.decode(out[0][1], fb) >= 0
            bad = out[1][1]
            code = decoder.decode(bad, fb)  # never raises
            assert code < 0, f"{name}: a malformed frame was accepted: {bad}"
            cat = _category(orig, bad, code)
            seen[cat] = seen.get(cat, 0) + 1
            n_bad += 1
    c = inj.counts
    assert sum(c.malformed) == n_bad and c.malformed_skipped == 0
    by_kind = dict(zip(MALFORMED_KINDS, c.malformed))
    assert seen.get("wrong_dlc", 0) == by_kind["wrong_dlc"]
    assert seen.get("unknown_id", 0) == by_kind["unknown_id"]
    assert seen.get("wrong_node", 0) == by_kind["wrong_node"]
    assert seen.get("nan_or_inf", 0) == by_kind["nan"] + by_kind["inf"]
    assert all(v > 0 for v in by_kind.values()), by_kind  # every kind is produced for motion frames


def test_unknown_ids_never_address_a_configured_drive() -> None:
    inj = FaultInjector(
        faults(malformed={"rate": 1.0, "wrong_dlc": False, "nan": False, "inf": False, "wrong_node": False}),
        seed=2,
        protocol="odrive",
        wheels=ODRIVE_WHEELS,
    )
    ids = set()
    for k in range(3000):
        ids.add(list(inj.outgoing(enc(k % 3), k * 1e-3))[1][1].arbitration_id)
    assert len(ids) > 500
    assert all(od.split_id(i)[0] not in (0, 1, 2) for i in ids)  # no command to nodes 0..2 (nor NMT 0x000)


def test_malformed_rate_and_replace_mode() -> None:
    inj = FaultInjector(
        faults(
            malformed={
                "rate": 0.05,
                "mode": "replace",
                "wrong_dlc": True,
                "nan": False,
                "inf": False,
                "unknown_id": False,
                "wrong_node": False,
            }
        ),
        seed=9,
        protocol="odrive",
        wheels=ODRIVE_WHEELS,
    )
    replaced = 0
    for k in range(20_000):
        msg = enc(k % 3)
        out = list(inj.outgoing(msg, k * 1e-3))
        assert len(out) == 1
        if out[0][1] is not msg:
            replaced += 1
            assert out[0][1].dlc < 8
    assert replaced == inj.counts.malformed[0]
    assert replaced / 20_000 == pytest.approx(0.05, abs=0.007)


def test_heartbeats_get_kinds_that_make_them_invalid() -> None:
    # a heartbeat has no float: NaN/Inf cannot make it invalid, another kind is used instead
    inj = FaultInjector(
        faults(
            malformed={
                "rate": 1.0,
                "nan": True,
                "inf": True,
                "wrong_dlc": True,
                "unknown_id": False,
                "wrong_node": False,
            }
        ),
        seed=1,
        protocol="odrive",
        wheels=ODRIVE_WHEELS,
    )
    decoder = get_protocol("odrive")
    decoder.configure(ODRIVE_WHEELS)
    fb = WheelFeedback(3)
    for k in range(200):
        out = list(inj.outgoing(hb(k % 3), k * 0.1))
        assert decoder.decode(out[1][1], fb) == REJECT_DLC
    assert inj.counts.malformed[1] == inj.counts.malformed[2] == 0


# --------------------------------------------------------------------------------------------------
# events: driver error, plant changes; encoder faults
# --------------------------------------------------------------------------------------------------


def test_driver_error_reaches_the_odrive_heartbeat(pair) -> None:
    bus, probe = pair
    inj = FaultInjector(load_faults(FAULTS_DIR / "driver-error.yaml"))
    emu = ODriveEmulator(
        bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=1000, heartbeat_rate_hz=100, frame_hook=inj.hook
    )
    inj.attach(emu)
    decoder = get_protocol("odrive")
    decoder.configure(ODRIVE_WHEELS)
    fb = WheelFeedback(3)
    first_error_t = None
    for k in range(6000):
        t = k * 1e-3
        emu.tick(t)
        for m in _drain(probe):
            decoder.decode(m, fb)
        if first_error_t is None and fb.axis_error[1] != 0:
            first_error_t = t
    assert fb.axis_error[1] == 0x40 and fb.axis_error[0] == 0 and fb.axis_error[2] == 0
    assert first_error_t is not None and 5.0 <= first_error_t <= 5.0 + 0.01 + 1e-9  # next heartbeat (100 Hz)
    assert inj.counts.driver_errors == 1


def test_driver_error_on_a_protocol_without_status_is_refused(pair) -> None:
    bus, _ = pair
    inj = FaultInjector(load_faults(FAULTS_DIR / "driver-error.yaml"))
    emu = DJIEmulator(bus, FakePlant(), DJI_WHEELS, frame_hook=inj.hook)
    with pytest.raises(ValueError, match="cannot report a driver error"):
        inj.attach(emu)


def test_driver_errors_and_plant_changes_due_once() -> None:
    inj = FaultInjector(load_faults(FAULTS_DIR / "plant-uncertainty.yaml"))
    assert list(inj.driver_errors_due(100.0)) == []
    assert list(inj.plant_changes_due(0.0)) == [("c", 5.0), ("m", 1.2)]
    assert list(inj.plant_changes_due(1.0)) == []
    inj = FaultInjector(faults(driver_error={"wheel": 2, "at_s": 1.0, "code": 0x800}))
    assert list(inj.driver_errors_due(0.999)) == []
    assert list(inj.driver_errors_due(1.0)) == [(2, 0x800)]
    assert list(inj.driver_errors_due(2.0)) == []


class FakePlantSim:
    """The attach() target shape of hil.plant_sim.PlantSimulator: .emulator and .body."""

    def __init__(self, bus: can.BusABC, hook) -> None:
        self.body = RigidBodyPlant(PlantConfig(), wheels=True)
        self.emulator = ODriveEmulator(
            bus, self, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, frame_hook=hook
        )

    def wheel_angles(self):
        return self.body.wheel_angles()

    def wheel_speeds(self):
        return self.body.wheel_speeds()

    def set_wheel_torques(self, t0, t1, t2):
        pass


def test_plant_changes_applied_to_an_attached_plant(pair) -> None:
    bus, _ = pair
    inj = FaultInjector(load_faults(FAULTS_DIR / "plant-uncertainty.yaml"))
    sim = FakePlantSim(bus, inj.hook)
    inj.attach(sim)
    base = sim.body.cfg
    sim.emulator.feedback_now(0.0)
    assert sim.body.cfg.c == pytest.approx(5.0 * base.c)
    assert sim.body.cfg.m == pytest.approx(1.2 * base.m)
    assert sim.body.cfg.Iv == base.Iv
    sim.emulator.feedback_now(1.0)
    assert sim.body.cfg.c == pytest.approx(5.0 * base.c)  # not cumulative, applied once
    assert inj.counts.plant_changes == 1


def test_encoder_noise_and_quantisation() -> None:
    plant = FakePlant()
    plant.angles = [0.1234, -2.5, 7.0]
    inj = FaultInjector(faults(encoder={"counts_per_rev": 1000}))
    noisy = NoisyEncoderPlant(plant, inj)
    q = 2 * math.pi / 1000
    for a, b in zip(noisy.wheel_angles(), plant.angles):
        assert abs(a - b) <= q / 2 + 1e-12
        assert a / q == pytest.approx(round(a / q), abs=1e-9)
    assert list(noisy.wheel_speeds()) == plant.speeds
    inj = FaultInjector(faults(encoder={"angle_noise_std": 0.01, "speed_noise_std": 0.5}), seed=4)
    noisy = NoisyEncoderPlant(plant, inj)
    da = [noisy.wheel_angles()[0] - plant.angles[0] for _ in range(4000)]
    dv = [noisy.wheel_speeds()[1] - plant.speeds[1] for _ in range(4000)]
    assert statistics.stdev(da) == pytest.approx(0.01, rel=0.05)
    assert statistics.stdev(dv) == pytest.approx(0.5, rel=0.05)
    assert noisy.angles is plant.angles  # everything else is the plant's


def test_attach_wraps_the_emulator_plant_for_encoder_faults(pair) -> None:
    bus, probe = pair
    inj = FaultInjector(faults(encoder={"counts_per_rev": 16}))
    plant = FakePlant()
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, frame_hook=inj.hook)
    inj.attach(emu)
    inj.attach(emu)  # idempotent: not wrapped twice
    assert isinstance(emu.plant, NoisyEncoderPlant) and not isinstance(emu.plant._plant, NoisyEncoderPlant)
    emu.feedback_now(0.0)
    pos, _ = od.decode_encoder_estimates(_drain(probe)[0].data)
    assert pos == pytest.approx(round(0.1 / (2 * math.pi / 16)) / 16, abs=1e-6)  # wheel 0: 0.1 rad → counts


def test_summary_for_metrics() -> None:
    inj = FaultInjector(load_faults(FAULTS_DIR / "feedback-loss-20.yaml"), seed=1)
    for k in range(100):
        inj.outgoing(enc(0), k * 1e-3)
    s = inj.summary()
    assert s["description"] and s["seed"] == 1 and s["frames"] == 100
    assert s["dropped"] == s["lost"] and set(s["malformed"]) == set(MALFORMED_KINDS)


# --------------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------------


def _problems(tmp_path: Path, text: str) -> list[str]:
    p = tmp_path / "f.yaml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_faults(p)
    assert all(line.startswith(str(p)) for line in e.value.problems)
    return e.value.problems


def test_unknown_key_names_the_path_and_suggests(tmp_path: Path) -> None:
    (p,) = _problems(tmp_path, "loss:\n  probabilty: 0.2\n")
    assert "loss.probabilty: unknown key" in p and "did you mean 'probability'" in p


def test_out_of_range_and_wrong_type(tmp_path: Path) -> None:
    problems = _problems(tmp_path, "loss:\n  probability: 1.5\nlatency:\n  delay_s: soon\nwheel_dropout:\n  wheel: 3\n")
    text = "\n".join(problems)
    assert "loss.probability: must be <= 1" in text
    assert "latency.delay_s: expected a number" in text
    assert "wheel_dropout.wheel: must be <= 2" in text


def test_window_and_cross_field_errors(tmp_path: Path) -> None:
    (p,) = _problems(tmp_path, "silence:\n  start_s: 5\n  end_s: 4\n")
    assert "silence:" in p and "end_s" in p
    (p,) = _problems(
        tmp_path,
        "malformed:\n  rate: 0.1\n  wrong_dlc: false\n  nan: false\n  inf: false\n"
        "  unknown_id: false\n  wrong_node: false\n",
    )
    assert "malformed:" in p and "kind" in p
    (p,) = _problems(tmp_path, "expected:\n  outcome: completes\n  stop_reason: barrier\n")
    assert "expected:" in p
    (p,) = _problems(tmp_path, "expected:\n  outcome: safe_stop\n  stop_reason: exploded\n")
    assert "expected.stop_reason: must be one of" in p


def test_malformed_yaml_and_wrong_top_level(tmp_path: Path) -> None:
    (p,) = _problems(tmp_path, "loss: [1, 2\n")
    assert "malformed YAML at line" in p
    (p,) = _problems(tmp_path, "- 1\n- 2\n")
    assert "top level must be a mapping" in p
    (p,) = _problems(tmp_path, "loss: 0.2\n")
    assert "loss: expected a mapping" in p
    with pytest.raises(ConfigError, match="cannot read"):
        load_faults(tmp_path / "missing.yaml")


def test_empty_file_is_an_error_and_braces_mean_no_faults(tmp_path: Path) -> None:
    # issue 10: an empty file is more likely the wrong file than a wish for no faults (omit --faults for that)
    p = tmp_path / "none.yaml"
    p.write_text("# nothing\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="fault file is empty") as e:
        load_faults(p)
    assert e.value.kind == "fault file" and e.value.source == str(p)
    p.write_text("{}  # every default: no faults\n", encoding="utf-8")
    assert load_faults(p) == FaultConfig()


_KEYS = st.sampled_from(
    [
        "description",
        "seed",
        "loss",
        "latency",
        "silence",
        "wheel_dropout",
        "malformed",
        "driver_error",
        "encoder",
        "plant",
        "expected",
        "probability",
        "burst_rate_hz",
        "burst_length",
        "frames",
        "start_s",
        "end_s",
        "delay_s",
        "jitter_s",
        "commands",
        "wheel",
        "rate",
        "mode",
        "nan",
        "inf",
        "at_s",
        "code",
        "counts_per_rev",
        "friction_factor",
        "outcome",
        "stop_reason",
    ]
) | st.text(max_size=8)
_SCALARS = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=10)
    | st.sampled_from(["all", "feedback", "insert", "replace", "safe_stop", "barrier"])
)
_YAMLISH = st.recursive(
    _SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(_KEYS | st.integers(), inner, max_size=5),
    max_leaves=20,
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.dictionaries(_KEYS, _YAMLISH, max_size=6))
def test_loader_raises_only_config_error(data: dict) -> None:
    try:
        cfg = parse_faults(data)
    except ConfigError as e:
        assert e.problems and all(isinstance(p, str) and p for p in e.problems)
    else:
        assert isinstance(cfg, FaultConfig)
        assert dataclasses.asdict(cfg)  # a well-formed, complete config


@settings(max_examples=60, deadline=None)
@given(data=st.dictionaries(_KEYS, _YAMLISH, max_size=4))
def test_file_loader_raises_only_config_error(tmp_path_factory, data: dict) -> None:
    p = tmp_path_factory.mktemp("h") / "f.yaml"
    try:
        p.write_text(yaml.safe_dump(data), encoding="utf-8")
    except (yaml.YAMLError, ValueError, UnicodeEncodeError):
        return  # not representable as YAML text
    try:
        load_faults(p)
    except ConfigError:
        pass
