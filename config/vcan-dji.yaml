# The paper's scenario (CONTROL.md §5) on a robot played by `omr plant` over a kernel vcan0: three DJI C620
# ESCs with M3508 motors, everything as config/robot-dji.yaml runs a real robot, but at 100 Hz and with
# timeouts that ride through the stalls of a machine the controller shares with the plant process.
#
#   omr plant --config config/vcan-dji.yaml --bus socketcan --channel vcan0 &
#   omr probe --config config/vcan-dji.yaml
#   omr run   --config config/vcan-dji.yaml --duration 5
#
# 100 Hz control, and the emulated C620s' feedback at 200 Hz instead of their real 1 kHz: a uniprocessor
# User-Mode Linux guest (CI's vcan) cannot read 3000 frames/s beside the loop and the plant (measured there:
# 1 kHz feedback held the loop to ≈ 50–63 Hz; 200 Hz lets it run at ≈ 90 Hz, step p99 ≈ 11 ms).

initial:
  x1: [0.3, 0.45, -0.4]
  x2: [0.15, 0.15, 0.10]

reference:
  kind: sinusoid
  sinusoid:
    amplitude: [1.0, 1.5, 0.5]
    frequency: [0.2, 0.1, 0.1]

constraints:
  kc1: [1.5, 2.0, 1.0]
  kc2: [0.3, 0.25, 0.15]
  tau_max: [1.0, 1.0, 1.0]
  tau_min: [1.0, 1.0, 1.0]

sim:
  Ts: 0.01
  horizon: 60.0
  trace_every: 1

motors:
  protocol: dji
  dji:
    node_ids: [1, 2, 3]

bus:
  interface: socketcan
  channel: vcan0

loop:
  clock: realtime
  sched_fifo: true
  priority: 80
  mlockall: true
  gc_freeze: true

estimator:
  angle_sigma: 0.002

safety:
  feedback_timeout_s: 0.25
  lookahead_s: 0.0            # the look-ahead's finite-difference ẋ2 turns the estimate's jumps after the guest's
                              # stalls into trips (measured: predicted |ω| 1.07·kc2, true 0.7); |x| ≥ 0.98·kc holds
  stop_cycles: 5
  startup_timeout_s: 5.0

hil:
  encoder_rate_hz: 200.0      # the C620s' feedback (a real one sends 1 kHz; see above)
  watchdog_timeout_s: 0.5     # the C620's command timeout (~0.1 s on a real one), loose for the guest
