# Fault scenario: the bus goes silent.
#
# What:  from t = 5 s no frame of any drive reaches the controller (feedback and heartbeats), as after a
#        bus-off, a cut cable or a dead transceiver. The controller's torque frames still reach the plant
#        (silence.commands: false), so the safe stop's zero torque is applied and the outcome is observable.
# When:  t = 5 s to the end of the run.
# Expected outcome: safe stop with stop_reason "stale_feedback" (the first wheel in order, wheel 0), within
#        safety.feedback_timeout_s + 2 control periods of t = 5 s (stop_latency_ms ≤ 2 periods, measured
#        from last feedback + timeout); zero torque for safety.stop_cycles cycles; exit code 1; states never
#        beyond kc1/kc2.
description: all frames from the drives stop at t = 5 s
silence:
  start_s: 5.0
  commands: false
expected:
  outcome: safe_stop
  stop_reason: stale_feedback
