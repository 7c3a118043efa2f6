# The embedded default (`omr sim`, `omr hil`, `omr tune`, `omr robust`, `make demo` without --config): the paper
# scenario of config/paper.yaml — same robot, plant, disturbance, reference, constraints, start and horizon —
# with the noise-robust modification of eq. 29 on (CONTROL.md §7, README "On measured signals") and gains tuned
# for measured signals (the Kalman estimates, through the drives' quantisation), ODrive and DJI alike.
#
# [tuned]: a value that differs from config/paper.yaml (the paper's value in parentheses). Found by
#   omr tune --config B --protocol odrive,dji --trials 160 --jobs 2        (trial 101 of the study, seed 0)
# with B = config/paper.yaml plus `dsc.adaptation: {dead_zone: true, n_sigma: 0.5}` and the default search space
# config/tuning.yaml; values rounded to 4 digits. Chosen among the trials that meet every target of issue 7 on
# both drives as the one that also never stopped on the hardest starts of `omr robust` (README "On measured
# signals": the figures of this file in lockstep HIL and in the Monte Carlo).

robot:              # the controller's NOMINAL model (friction is learnt by the NN, so it is not here)
  m: 10.0           # kg            [sister]
  Iv: 20.0          # kg·m²         [sister]
  Iw: 0.10          # kg·m²         [sister]
  r: 0.10           # m             [sister]
  L: 0.50           # m             [sister]
  k: 1.0            #               [sister]

plant:              # the TRUE robot of the simulator / HIL plant (equal to nominal here; uncertainty studies change only this)
  m: 10.0
  Iv: 20.0
  Iw: 0.10
  r: 0.10
  L: 0.50
  c: 0.01           # N·m·s viscous friction, unknown to the controller  [sister]
  k: 1.0
  disturbance:      # τ_d(t) = [0.01 sin 0.1t, 0.02 sin 0.2t, 0.5 sin 0.03t] N·m  [sister]
    amplitude: [0.01, 0.02, 0.5]
    frequency: [0.1, 0.2, 0.03]
    phase: [0.0, 0.0, 0.0]
  substeps: 1       # plant RK4 at 1 ms  [chosen]

initial:
  x1: [0.3, 0.45, -0.4]     # [sister]
  x2: [0.15, 0.15, 0.10]    # [chosen]

reference:          # x1d(t) = [sin 0.2t, 1.5 sin 0.1t, 0.5 sin 0.1t]  [sister]
  kind: sinusoid
  sinusoid:
    amplitude: [1.0, 1.5, 0.5]
    frequency: [0.2, 0.1, 0.1]

constraints:
  kc1: [1.5, 2.0, 1.0]      # m, m, rad        [sister]
  kc2: [0.3, 0.25, 0.15]    # m/s, m/s, rad/s  [sister]
  tau_max: [1.0, 1.0, 1.0]  # N·m              [sister]
  tau_min: [1.0, 1.0, 1.0]

dsc:                # shared by blf-dsc (eq. 26) and quadratic-dsc (eq. 47)
  k1: [0.141, 0.141, 0.141]   # [tuned] (0.1)
  k2: [0.1024, 0.1024, 0.1024]   # [tuned] (0.5)
  k3: [0.5, 0.5, 0.5]       # [chosen]
  K_lambda: 1.0             # [chosen]  (> ½ + k3² = 0.75)
  half_s_gain: 0.02374          # [tuned] (0.5) coefficient of the −½ s term: the barrier's noise gain
  eps: 0.4039                   # [tuned] (0.05) boundary layer of tanh(s/ε), well above the noise of s (≈ 0.02)
  kb1: [0.5, 0.5, 0.5]      # [sister]  (= kc1 − A0)
  kb2: [0.1801, 0.1801, 0.1801]  # [tuned] (0.1) Remark 3: above kc2 − (A1 + k1 kb1); the noise gain 1/kb2² drops 3.2×
  differentiator:
    lambda1: 5.142          # [tuned] (2.0)
    lambda2: 1.73          # [tuned] (1.5)
    alpha_ddot_bound: 0.5   # C for the gain condition (λ1 ≥ 1.90 for λ2 = 1.73)
    substeps: 10
  network:
    n_centres: 10           # [paper]
    eta: 4.0                # [paper]
    centre_min: -1.0        # [chosen]
    centre_max: 1.0         # [chosen]
    Gamma: 1.156            # [tuned] (1.0)
    sigma: 0.02275           # [tuned] (0.2)
  robust:
    gamma_rho: 1.55        # [tuned] (1.0)
    sigma_rho: 0.1501        # [tuned] (0.2)
    rho0: 0.0
  adaptation:               # the noise-robust modification of eq. 29, a departure from the paper (CONTROL.md §7)
    dead_zone: true         # [tuned] (false: the paper's law) Ŵ_i frozen and ρ̂ driven by s − δ sat(s/δ) while |s_i| ≤ δ_i
    n_sigma: 0.3139         # [tuned] (3, unused there) δ_i = n_sigma σ_v,i / kb2_i², σ_v the estimator's own steady-state σ
    velocity_sigma: null    # null: the estimator's σ_v, here 1.4 mm/s (ODrive), 0.7 mm/s (DJI): δ ≈ 0.013, 0.007
    rho_max: null           # no projection of ρ̂

pd:                 # [chosen]
  Kp: [20.0, 20.0, 20.0]
  Kd: [6.0, 6.0, 6.0]

sim:
  horizon: 50.0     # s   [chosen]
  Ts: 0.001         # s   [chosen]
  trace_every: 10

estimator:          # the wheel Kalman filters (not in paper.yaml: its values are the schema defaults)
  accel_psd: 0.0629 # [tuned] (2.0) white wheel-acceleration PSD: a lower bandwidth, less noise in the velocity

metrics:
  transient_s: 10.0 # the effort block leaves out the first 10 s
