# Fault scenario: 2 ms extra latency on motion feedback.
#
# What:  every motion feedback frame is delivered 2 ms (two control periods at 1 kHz) after it was sent;
#        no jitter, so the order is kept. Heartbeats are on time (frames: feedback), so start-up is unchanged.
# When:  from t = 0 to the end of the run.
# Expected outcome: the run completes. The controller acts on 2-period-old measurements (in lockstep the
#        delay is quantised to the plant's cycle); tracking degrades a little, constraints and torque limits
#        hold. The feedback age stays ≈ 2 ms < 20 ms: no stale-feedback stop. `faults.delayed` counts frames.
description: 2 ms latency on motion feedback
latency:
  delay_s: 0.002
  jitter_s: 0.0
  frames: feedback
expected:
  outcome: completes
