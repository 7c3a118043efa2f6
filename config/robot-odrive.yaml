# A real robot with three ODrive axes (firmware 0.5.x, CANSimple) on can0, the BLF controller at 500 Hz.
#
# Start from here: measure your robot's m, Iv, Iw, r, L, k for `robot:`; set the node ids, gear ratios and
# directions of your drives in `motors.odrive:`; keep `constraints:` inside what the robot may do. Every key is
# in the README's configuration reference (`omr describe-config`); unknown keys are errors.
#
# On each ODrive, once, with odrivetool (CANSimple cannot set these; README "On the robot"):
#   odrv0.can.config.baud_rate = 1000000
#   odrv0.axis0.config.can.node_id = 0            # 1 and 2 for the other wheels (motors.odrive.node_ids)
#   odrv0.axis0.config.can.heartbeat_rate_ms = 100
#   odrv0.axis0.config.can.encoder_rate_ms = 2    # = the control period (sim.Ts)
#   odrv0.axis0.config.enable_watchdog = True
#   odrv0.axis0.config.watchdog_timeout = 0.1     # s: the drive disarms 100 ms after our last frame
#   odrv0.axis0.motor.config.pre_calibrated = True, odrv0.axis0.encoder.config.pre_calibrated = True
#   odrv0.save_configuration()
#
# Bring the bus up:   sudo ip link set can0 up type can bitrate 1000000 restart-ms 100
# Check the file:     omr check-config config/robot-odrive.yaml
# See the drives:     omr probe --config config/robot-odrive.yaml
# One wheel, gently:  omr spin --config config/robot-odrive.yaml --wheel 0 --torque 0.05 --seconds 2
# Run:                omr run --config config/robot-odrive.yaml --duration 60
# Without a robot:    omr plant --config config/robot-odrive.yaml --bus socketcan --channel vcan0 (README)

robot:              # the controller's NOMINAL model: measure yours (friction is learnt by the network)
  m: 10.0           # kg
  Iv: 20.0          # kg·m²
  Iw: 0.10          # kg·m²
  r: 0.10           # m
  L: 0.50           # m
  k: 1.0

initial:            # the robot starts at rest at the origin of its odometry
  x1: [0.0, 0.0, 0.0]
  x2: [0.0, 0.0, 0.0]

reference:          # a gentle trajectory a robot at rest can join: |ẋ1d(0)| = (0.05, 0.05, 0.03) < kb2
  kind: sinusoid
  sinusoid:
    amplitude: [0.5, 0.5, 0.3]
    frequency: [0.1, 0.1, 0.1]

constraints:        # |x1| < kc1, |x2| < kc2 are never crossed (the supervisor stops at 98 % of them)
  kc1: [1.0, 1.0, 0.8]        # m, m, rad: keep the room around the start point clear
  kc2: [0.3, 0.25, 0.15]      # m/s, m/s, rad/s
  tau_max: [1.0, 1.0, 1.0]    # N·m at the wheel; enforced once, by the supervisor, on every torque sent
  tau_min: [1.0, 1.0, 1.0]

dsc:
  kb1: [0.5, 0.5, 0.5]
  kb2: [0.1, 0.1, 0.1]

sim:
  Ts: 0.002         # 500 Hz: 3 torque commands + 3 encoder frames per cycle ≈ 41 % of a 1 Mbit/s bus
  horizon: 60.0     # omr run's default duration [s]
  trace_every: 5

motors:
  protocol: odrive
  odrive:
    node_ids: [0, 1, 2]         # axis.config.can.node_id of the drive of wheel 0, 1, 2 (CONTROL.md §1 order)
    gear_ratio: [1.0, 1.0, 1.0] # motor revolutions per wheel revolution
    direction: [1, 1, 1]        # −1 where a positive motor torque turns the wheel backwards
    torque_constant: [0.04, 0.04, 0.04]

bus:
  interface: socketcan
  channel: can0
  bitrate: 1000000

loop:
  clock: realtime   # the robot always runs on the wall clock (omr run enforces it)
  sched_fifo: true  # needs root or CAP_SYS_NICE (the systemd unit grants it); a warning, not an error, without
  priority: 80
  mlockall: true    # needs CAP_IPC_LOCK or LimitMEMLOCK=infinity
  gc_freeze: true
  cpus: []          # e.g. [3] with `isolcpus=3` on the kernel command line

estimator:
  encoder_cpr: 8192
  angle_sigma: 0.002

safety:
  feedback_timeout_s: 0.02   # 10 periods: an encoder frame is due every 2 ms
  stop_cycles: 10            # 20 ms of zero torque before the drives are set IDLE
  startup_timeout_s: 2.0     # each bring-up step waits at most this long

hil:                # only for `omr plant` / `omr hil` with this file: how the emulated drives are set up
  encoder_rate_hz: 500.0     # = axis.config.can.encoder_rate_ms = 2
  heartbeat_rate_hz: 10.0
  watchdog_timeout_s: 0.1    # = axis.config.watchdog_timeout
