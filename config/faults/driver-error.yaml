# Fault scenario: a drive reports an axis error.
#
# What:  at t = 5 s wheel 1's drive latches axis error 0x40 (ODrive MOTOR_FAILED) and reports it in its
#        heartbeats from then on (the emulator's axis_error; the emulator decides what else the error does).
#        ODrive only: a DJI C620 has no error status frame, and attaching this scenario to the DJI emulator
#        is refused with a clear error.
# When:  t = 5 s.
# Expected outcome: safe stop with stop_reason "driver_error", stop_detail naming wheel 1, its node id and
#        0x40, at the first heartbeat after t = 5 s (≤ 1 / hil.heartbeat_rate_hz + 1 period later); exit code 1.
description: wheel 1 reports axis error 0x40 (MOTOR_FAILED) at t = 5 s
driver_error:
  wheel: 1
  at_s: 5.0
  code: 0x40
expected:
  outcome: safe_stop
  stop_reason: driver_error
