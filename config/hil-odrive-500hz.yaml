# Realtime HIL at 500 Hz with ODrive CANSimple drives (3 commands + 3 feedbacks per cycle: ~41 % of a
# 1 Mbit/s bus at worst-case stuffing; 1 kHz would need ~81 %). Otherwise the paper scenario (CONTROL.md §5): Zheng et al., Adv. Mech. Eng. 2019, with the sister paper's numbers.
# Tags: [paper] stated in the paper, [sister] sister paper, [recon] reconstruction, [chosen] tuned choice.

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
  k1: [0.1, 0.1, 0.1]       # [sister]
  k2: [0.5, 0.5, 0.5]       # [sister]
  k3: [0.5, 0.5, 0.5]       # [chosen]
  K_lambda: 1.0             # [chosen]  (> ½ + k3² = 0.75)
  half_s_gain: 0.5          # [chosen]  coefficient of the −½ s term
  eps: 0.05                 # [chosen]
  kb1: [0.5, 0.5, 0.5]      # [sister]  (= kc1 − A0)
  kb2: [0.1, 0.1, 0.1]      # [sister]  (Remark 3: larger than the conservative kc2 − (A1 + k1 kb1))
  differentiator:
    lambda1: 2.0            # [chosen]
    lambda2: 1.5            # [chosen]
    alpha_ddot_bound: 0.5   # C for the gain condition (λ1 = 2 is exactly the minimum for λ2 = 1.5)
    substeps: 10
  network:
    n_centres: 10           # [paper]
    eta: 4.0                # [paper]
    centre_min: -1.0        # [chosen]
    centre_max: 1.0         # [chosen]
    Gamma: 1.0              # [chosen]
    sigma: 0.2              # [chosen]
  robust:
    gamma_rho: 1.0          # [chosen]
    sigma_rho: 0.2          # [chosen]
    rho0: 0.0

pd:                 # [chosen]
  Kp: [20.0, 20.0, 20.0]
  Kd: [6.0, 6.0, 6.0]

sim:
  horizon: 50.0     # s   [chosen]
  Ts: 0.002         # s   500 Hz control period
  trace_every: 5

motors:
  protocol: odrive

loop:
  clock: realtime
  # SCHED_FIFO for the loop and the emulated drives (the default, loop.sched_fifo; needs root or CAP_SYS_NICE),
  # and the supervisor counts feedback age in the loop's own running time (a stall of the whole machine is
  # credited, safety.max_loop_gap_s bounds it): the defaults of safety: and hil: hold on this shared VM. The
  # estimator's angle σ includes the timing of a realtime reading (estimator.timing_sigma_s).

hil:
  encoder_rate_hz: 500.0   # Get_Encoder_Estimates cyclic at the control rate
