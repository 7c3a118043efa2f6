# Fault scenario: one wheel's drive goes silent.
#
# What:  from t = 5 s the node of wheel 2 (0-based: the third wheel in the config's per-wheel lists; node id
#        as configured) sends nothing — neither feedback nor heartbeat — as a crashed or unplugged driver.
#        The other two wheels keep reporting.
# When:  t = 5 s to the end of the run.
# Expected outcome: safe stop with stop_reason "stale_feedback"; stop_detail names wheel 2 and its node id;
#        within safety.feedback_timeout_s + 2 control periods of t = 5 s; exit code 1.
description: wheel 2's node silent from t = 5 s
wheel_dropout:
  wheel: 2
  start_s: 5.0
expected:
  outcome: safe_stop
  stop_reason: stale_feedback
