"""Reading a CAN log for the stop sequence (issue 10: "the drives are never left armed").

Shared by the stage-by-stage tests on the virtual bus (tests/test_stop_sequence.py) and on vcan
(tests/test_vcan_robot.py). Imported as ``stopcheck`` (tests/ is on sys.path).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import can

from drivers import dji
from drivers import odrive as od


def odrive_axes_left_safe(msgs: Sequence[can.Message], nodes: Iterable[int]) -> dict[int, str]:
    """Per node that was armed (sent Set_Axis_State CLOSED_LOOP_CONTROL): "ok" if its last torque command is
    zero and a Set_Axis_State IDLE follows both its last torque command and its last closed-loop request,
    else what is wrong. Nodes never armed are left out."""
    out: dict[int, str] = {}
    for n in nodes:
        torques: list[tuple[int, float]] = []
        states: list[tuple[int, int]] = []
        for k, msg in enumerate(msgs):
            if msg.is_extended_id or msg.arbitration_id >> 5 != n or len(msg.data) != 8:
                continue
            cmd = msg.arbitration_id & 0x1F
            if cmd == od.SET_INPUT_TORQUE:
                torques.append((k, od.decode_input_torque(msg.data)))
            elif cmd == od.SET_AXIS_STATE:
                states.append((k, od.decode_set_axis_state(msg.data)))
        armed = [k for k, s in states if s == od.AxisState.CLOSED_LOOP_CONTROL]
        if not armed:
            continue
        idle = [k for k, s in states if s == od.AxisState.IDLE]
        if not torques:
            out[n] = "armed but no torque command at all"
        elif torques[-1][1] != 0.0:
            out[n] = f"last torque command {torques[-1][1]:g} N·m, not zero"
        elif not idle or idle[-1] < torques[-1][0] or idle[-1] < armed[-1]:
            out[n] = "no Set_Axis_State IDLE after its last torque command / closed-loop request"
        elif not any(v == 0.0 and k < idle[-1] for k, v in torques):
            out[n] = "no zero torque before IDLE"
        else:
            out[n] = "ok"
    return out


def dji_left_safe(msgs: Sequence[can.Message], esc_ids: Iterable[int]) -> dict[int, str]:
    """Per ESC id that was commanded: "ok" if the last command frame carrying it says zero current."""
    out: dict[int, str] = {}
    for esc in esc_ids:
        cid, slot = dji.command_id(esc), dji.command_slot(esc)
        cmds = [dji.decode_command(m.data)[slot] for m in msgs
                if m.arbitration_id == cid and not m.is_extended_id and len(m.data) == 8]
        if cmds:
            out[esc] = "ok" if cmds[-1] == 0 else f"last current command {cmds[-1]} (raw), not zero"
    return out


def left_safe(msgs: Sequence[can.Message], protocol: str, nodes: Iterable[int]) -> dict[int, str]:
    """The protocol's check (ODrive: zero torque then IDLE; DJI: zero current last)."""
    return odrive_axes_left_safe(msgs, nodes) if protocol == "odrive" else dji_left_safe(msgs, nodes)


def nonzero_torque_sent(msgs: Sequence[can.Message], protocol: str) -> bool:
    """Some command on the bus asked for a torque (the robot was being driven, not only brought up)."""
    for m in msgs:
        if m.is_extended_id or len(m.data) != 8:
            continue
        if protocol == "odrive" and m.arbitration_id & 0x1F == od.SET_INPUT_TORQUE:
            if abs(od.decode_input_torque(m.data)) > 1e-6:
                return True
        elif protocol == "dji" and m.arbitration_id in (dji.COMMAND_ID_1_4, dji.COMMAND_ID_5_8):
            if any(dji.decode_command(m.data)):
                return True
    return False
