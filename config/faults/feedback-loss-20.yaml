# Fault scenario: 20 % random loss of motion feedback.
#
# What:  every Get_Encoder_Estimates (ODrive) / 0x200+id (DJI) frame is lost with probability 0.2,
#        independently; heartbeats are not touched (frames: feedback).
# When:  from t = 0 to the end of the run.
# Expected outcome: the run completes. The supervisor's stale-feedback timeout (safety.feedback_timeout_s,
#        20 ms = 20 periods at 1 kHz) is practically never reached: 20 losses in a row on one wheel has
#        probability 0.2^20 ≈ 1e-14. Tracking degrades slightly (the estimator predicts through the gaps);
#        states stay inside kc1/kc2, torques inside the limits. metrics `faults.lost` ≈ 20 % of the
#        feedback frames.
description: 20 % random loss of motion feedback frames
loss:
  probability: 0.2
  frames: feedback
expected:
  outcome: completes
