# Fault scenario: the robot is not what the plant config says.
#
# What:  the true viscous wheel friction is 5 × plant.c and the true body mass 1.2 × plant.m (+20 %), e.g.
#        a payload and worn bearings. The controller's nominal model (robot:) is unchanged: the RBF network
#        and the robust term have to absorb the difference.
# When:  from t = 0 (applied at the plant's first frame).
# Expected outcome: the run completes; the BLF-DSC keeps |x1| < kc1, |x2| < kc2 and the torque within its
#        limits (tracking error larger than nominal while the network adapts). A comparison controller may
#        end in a safe stop (state_limit or barrier): that is the supervisor doing its job.
description: friction × 5 and mass + 20 % from t = 0
plant:
  at_s: 0.0
  friction_factor: 5.0
  mass_factor: 1.2
expected:
  outcome: completes
