# The default search space of `omr tune` (format: tools/tune_space.py): config key → range. A vector key takes
# one value for all three axes unless `per_axis: true`. Trials whose config fails the feasibility checks (CONTROL.md §3) are
# infeasible and pruned; runs that stop, breach a bound or saturate more than `constraints.saturation_fraction`
# of the time after metrics.transient_s are infeasible.
params:
  # step 1 / step 2 gains (eq. 11, 26)
  dsc.k1:                      {low: 0.05, high: 0.3, log: true}
  dsc.k2:                      {low: 0.1, high: 5.0, log: true}
  dsc.half_s_gain:             {low: 0.02, high: 1.0, log: true}
  dsc.kb2:                     {low: 0.1, high: 0.2}
  # robust term and adaptation (eq. 26, 29) and the noise-robust modification (CONTROL.md §7)
  dsc.eps:                     {low: 0.02, high: 2.0, log: true}
  dsc.robust.gamma_rho:        {low: 0.0, high: 2.0}
  dsc.robust.sigma_rho:        {low: 0.05, high: 2.0, log: true}
  dsc.network.Gamma:           {low: 0.1, high: 5.0, log: true}
  dsc.network.sigma:           {low: 0.02, high: 1.0, log: true}
  # the dead zone is on or off as in the base config; to search that choice too, add
  #   dsc.adaptation.dead_zone: {choices: [true, false]}
  # n_sigma counts the estimator's own steady-state σ (about 6× the measured velocity noise in the lockstep HIL)
  dsc.adaptation.n_sigma:      {low: 0.05, high: 1.5, log: true}
  # Levant differentiator (eq. 19; λ1 below the gain condition for λ2 is an infeasible trial)
  dsc.differentiator.lambda1:  {low: 1.7, high: 6.0, log: true}
  dsc.differentiator.lambda2:  {low: 1.0, high: 4.0, log: true}
  # the estimator's bandwidth (white wheel-acceleration PSD of the Kalman filters)
  estimator.accel_psd:         {low: 0.005, high: 5.0, log: true}
constraints:
  saturation_fraction: 0.01
