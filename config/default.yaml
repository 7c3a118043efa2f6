robot:
  m: 10.0
  Iv: 20.0
  Iw: 0.1
  r: 0.1
  L: 0.5
  k: 1.0
plant:
  m: 10.0
  Iv: 20.0
  Iw: 0.1
  r: 0.1
  L: 0.5
  c: 0.01
  k: 1.0
  disturbance:
    amplitude:
    - 0.01
    - 0.02
    - 0.5
    frequency:
    - 0.1
    - 0.2
    - 0.03
    phase:
    - 0.0
    - 0.0
    - 0.0
  substeps: 1
initial:
  x1:
  - 0.3
  - 0.45
  - -0.4
  x2:
  - 0.15
  - 0.15
  - 0.1
reference:
  kind: sinusoid
  sinusoid:
    amplitude:
    - 1.0
    - 1.5
    - 0.5
    frequency:
    - 0.2
    - 0.1
    - 0.1
constraints:
  kc1:
  - 1.5
  - 2.0
  - 1.0
  kc2:
  - 0.3
  - 0.25
  - 0.15
  tau_max:
  - 1.0
  - 1.0
  - 1.0
  tau_min:
  - 1.0
  - 1.0
  - 1.0
dsc:
  k1:
  - 0.1
  - 0.1
  - 0.1
  k2:
  - 0.5
  - 0.5
  - 0.5
  k3:
  - 0.5
  - 0.5
  - 0.5
  K_lambda: 1.0
  half_s_gain: 0.5
  eps: 0.05
  kb1:
  - 0.5
  - 0.5
  - 0.5
  kb2:
  - 0.1
  - 0.1
  - 0.1
  differentiator:
    lambda1: 2.0
    lambda2: 1.5
    alpha_ddot_bound: 0.5
    substeps: 10
  network:
    n_centres: 10
    eta: 4.0
    centre_min: -1.0
    centre_max: 1.0
    Gamma: 1.0
    sigma: 0.2
  robust:
    gamma_rho: 1.0
    sigma_rho: 0.2
    rho0: 0.0
  adaptation:
    dead_zone: true
    n_sigma: 0.5
pd:
  Kp:
  - 20.0
  - 20.0
  - 20.0
  Kd:
  - 6.0
  - 6.0
  - 6.0
sim:
  horizon: 50.0
  Ts: 0.001
  trace_every: 10
