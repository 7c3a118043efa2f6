# Fault scenario: garbage on the bus.
#
# What:  after 5 % of the drives' frames (chosen at random) a malformed copy is inserted (mode: insert; the
#        real frame still arrives). Kinds, equally likely: wrong DLC (truncated), a float32 NaN or ±Inf
#        written over a 4-byte slot, an id nobody decodes, the same frame from a node id that is not
#        configured. With the protocol known (always in `omr hil`/`omr plant`), each malformed frame is checked
#        to be rejected by the protocol's decoder; where a kind cannot make a given frame invalid (e.g. NaN in
#        an ODrive heartbeat, which has no float), another kind is used.
# When:  from t = 0 to the end of the run.
# Expected outcome: the run completes as without faults; every malformed frame is rejected and counted
#        (metrics `can.rejected` ≈ `faults.malformed_total` when no kernel filter drops them first: on
#        socketcan the unknown-id ones never reach the decoder).
description: 5 % malformed frames of every kind mixed in
malformed:
  rate: 0.05
  mode: insert
  wrong_dlc: true
  nan: true
  inf: true
  unknown_id: true
  wrong_node: true
expected:
  outcome: completes
