"""Any python-can interface in ``bus:``, a clear message when its driver is missing, and python-can's own
configuration (can.conf, CAN_* environment variables) only when asked for with ``from-can-config``."""

from __future__ import annotations

import subprocess
import sys
import uuid
from pathlib import Path

import can
import can.util
import pytest
import yaml

from drivers.bus import (
    BUS_INTERFACES,
    FROM_CAN_CONFIG,
    INSTALL_HINTS,
    INTERFACES,
    BusOpenError,
    open_bus,
    resolve_can_config,
)
from firmware_py.config import ConfigError, parse_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No host can.conf, no CAN_* variables, an empty can.rc: only what a test sets is seen."""
    conf = tmp_path / "can.conf"
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(conf)])
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can, "rc", {})
    return conf


def test_the_valid_names_are_python_cans() -> None:
    assert set(INTERFACES) == set(can.interfaces.VALID_INTERFACES)
    assert set(INSTALL_HINTS) <= set(INTERFACES)  # hints only for names python-can knows
    assert {"pcan", "slcan", "kvaser", "gs_usb", "socketcan", "virtual", "socketcand"} <= set(INTERFACES)
    assert BUS_INTERFACES == (*INTERFACES, FROM_CAN_CONFIG)


@pytest.mark.parametrize("name", ["pcan", "slcan", "kvaser", "gs_usb"])
def test_config_accepts_any_python_can_interface(name: str) -> None:
    cfg = parse_config({"bus": {"interface": name, "channel": "x"}})
    assert cfg.bus.interface == name


def test_config_rejects_an_unknown_interface_naming_the_choices() -> None:
    with pytest.raises(ConfigError) as e:
        parse_config({"bus": {"interface": "peak"}})
    (line,) = e.value.problems
    assert line.startswith("bus.interface: must be one of ") and "pcan" in line and "from-can-config" in line


# on this machine none of these drivers is installed (asserted below, so a host that has one shows up as a
# failure to look at rather than a silently different test): each message names what to install
@pytest.mark.parametrize(("name", "channel", "install"), [
    ("pcan", "PCAN_USBBUS1", "PCAN-Basic"),
    ("slcan", "/dev/ttyACM0", "python-can[serial]"),
    ("kvaser", "0", "CANlib"),
    ("gs_usb", "0", "python-can[gs-usb]"),
])
def test_a_missing_driver_says_what_to_install(name: str, channel: str, install: str) -> None:
    with pytest.raises(BusOpenError) as e:
        open_bus(name, channel, bitrate=1_000_000)
    msg = str(e.value)
    assert msg.startswith(f"cannot open {name} channel {channel!r}")
    assert "driver or library is missing" in msg and install in msg
    assert f"python-can.readthedocs.io/en/stable/interfaces/{name}.html" in msg


def test_an_unknown_interface_suggests_the_nearest_name() -> None:
    with pytest.raises(BusOpenError, match=r"unknown CAN interface 'pcan0' \(did you mean 'pcan'\?\)"):
        open_bus("pcan0", "PCAN_USBBUS1")


def test_omr_run_with_a_missing_driver_is_exit_2_without_traceback(tmp_path: Path) -> None:
    cfg = yaml.safe_load((ROOT / "config" / "paper.yaml").read_text())
    cfg["bus"] = {"interface": "pcan", "channel": "PCAN_USBBUS1"}
    f = tmp_path / "robot.yaml"
    f.write_text(yaml.safe_dump(cfg))
    r = subprocess.run([sys.executable, "-m", "firmware_py", "run", "--config", str(f), "--duration", "0.1",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    assert "cannot open pcan channel 'PCAN_USBBUS1'" in r.stderr and "PCAN-Basic" in r.stderr


def test_buses_ignore_a_hosts_can_conf(no_can_config: Path) -> None:
    """A can.conf asking for a bitrate and interface must not reach a bus opened with an explicit interface."""
    no_can_config.write_text("[default]\ninterface = pcan\nchannel = PCAN_USBBUS1\nreceive_own_messages = True\n")
    ch = f"omr-test-{uuid.uuid4().hex[:8]}-v"
    with open_bus("virtual", ch) as a, open_bus("virtual", ch) as b:
        a.send(can.Message(arbitration_id=0x1, data=b"\x01"))
        assert a.recv(0.05) is None  # receive_own_messages from can.conf was not applied
        assert b.recv(1.0).arbitration_id == 0x1


def test_from_can_config_reads_can_conf(no_can_config: Path) -> None:
    ch = f"omr-conf-{uuid.uuid4().hex[:8]}-v"
    no_can_config.write_text(f"[default]\ninterface = virtual\nchannel = {ch}\n")
    assert resolve_can_config()["channel"] == ch
    with open_bus(FROM_CAN_CONFIG, "vcan0") as a, open_bus("virtual", ch) as b:
        a.send(can.Message(arbitration_id=0x123, data=b"\x02"))
        assert b.recv(1.0).arbitration_id == 0x123  # the bus was the one named in can.conf, not vcan0


def test_from_can_config_environment_wins_over_the_file(no_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ch = f"omr-env-{uuid.uuid4().hex[:8]}-v"
    no_can_config.write_text("[default]\ninterface = pcan\nchannel = PCAN_USBBUS1\n")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", ch)
    with open_bus(FROM_CAN_CONFIG, "ignored") as a, open_bus("virtual", ch) as b:
        a.send(can.Message(arbitration_id=0x7, data=b""))
        assert b.recv(1.0).arbitration_id == 0x7


def test_from_can_config_with_nothing_configured_says_how(no_can_config: Path) -> None:
    with pytest.raises(BusOpenError, match="names no interface: set CAN_INTERFACE and CAN_CHANNEL") as e:
        open_bus(FROM_CAN_CONFIG, "vcan0")
    assert str(no_can_config) in str(e.value)


def test_from_can_config_with_an_unknown_interface(no_can_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "peak")
    with pytest.raises(BusOpenError, match="names interface 'peak', which python-can does not know"):
        open_bus(FROM_CAN_CONFIG, "vcan0")
