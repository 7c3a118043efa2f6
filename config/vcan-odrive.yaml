# The paper's scenario (CONTROL.md §5) on a robot played by `omr plant` over a kernel vcan0: three ODrive axes
# (CANSimple), everything as config/robot-odrive.yaml runs a real robot, but at 100 Hz and with timeouts that
# ride through the stalls of a machine the controller shares with the plant process.
#
#   omr plant --config config/vcan-odrive.yaml --bus socketcan --channel vcan0 &   # the robot's stand-in
#   omr probe --config config/vcan-odrive.yaml                                      # its three drives
#   omr run   --config config/vcan-odrive.yaml --duration 5                          # bring-up, run, stop
#
# 100 Hz is what a uniprocessor User-Mode Linux guest (CI's vcan, ../shared/tools/vcan-uml) sustains with both
# processes on its one CPU (measured there: 91–96 Hz achieved, step p99 ≈ 9–14 ms); a real robot runs
# config/robot-odrive.yaml at 500 Hz with a 20 ms feedback timeout.

initial:                      # the paper's initial state [sister]
  x1: [0.3, 0.45, -0.4]
  x2: [0.15, 0.15, 0.10]

reference:                    # x1d(t) = [sin 0.2t, 1.5 sin 0.1t, 0.5 sin 0.1t] [sister]
  kind: sinusoid
  sinusoid:
    amplitude: [1.0, 1.5, 0.5]
    frequency: [0.2, 0.1, 0.1]

constraints:                  # [sister]
  kc1: [1.5, 2.0, 1.0]
  kc2: [0.3, 0.25, 0.15]
  tau_max: [1.0, 1.0, 1.0]
  tau_min: [1.0, 1.0, 1.0]

sim:
  Ts: 0.01                    # 100 Hz (see above)
  horizon: 60.0
  trace_every: 1

motors:
  protocol: odrive
  odrive:
    node_ids: [0, 1, 2]

bus:
  interface: socketcan
  channel: vcan0

loop:                         # as on the robot: real time, locked memory, gc frozen (warnings where not permitted)
  clock: realtime
  sched_fifo: true
  priority: 80
  mlockall: true
  gc_freeze: true

estimator:
  angle_sigma: 0.002          # realtime: a reading's age is known to the bus timestamp's accuracy

safety:
  feedback_timeout_s: 0.25
  lookahead_s: 0.0            # the look-ahead's finite-difference ẋ2 turns the estimate's jumps after the guest's
                              # stalls into trips (measured: predicted |ω| 1.07·kc2, true 0.7); |x| ≥ 0.98·kc holds    # the guest stalls a process for tens of ms (step p99 ≈ 10 ms at 100 Hz)
  stop_cycles: 5
  startup_timeout_s: 5.0

hil:                          # the emulated drives
  encoder_rate_hz: 100.0      # axis.config.can.encoder_rate_ms = 10: one estimate per cycle
  heartbeat_rate_hz: 10.0
  watchdog_timeout_s: 0.5     # axis.config.watchdog_timeout, loose for the guest's stalls
