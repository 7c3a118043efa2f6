# An example real robot: three ODrive axes on can0 (CANSimple), the BLF controller at 500 Hz.
# Start from here: measure your robot's m, Iv, Iw, r, L, k for `robot:`; set the node ids, gear ratios and
# directions of your drives; keep `plant:` only for HIL runs of this file (`omr hil --config ...`).
#
# Bring the bus up first:  sudo ip link set can0 up type can bitrate 1000000
# Check the file:          omr check-config config/robot-example.yaml
# Run:                     omr run --config config/robot-example.yaml --duration 60

robot:
  m: 10.0
  Iv: 20.0
  Iw: 0.10
  r: 0.10
  L: 0.50
  k: 1.0

initial:            # the robot starts at rest at the origin (odometry starts here)
  x1: [0.0, 0.0, 0.0]
  x2: [0.0, 0.0, 0.0]

reference:          # a gentle trajectory that a robot at rest can join: |ẋ1d(0)| < kb2
  kind: sinusoid
  sinusoid:
    amplitude: [0.5, 0.5, 0.3]
    frequency: [0.1, 0.1, 0.1]

constraints:
  kc1: [1.0, 1.0, 0.8]
  kc2: [0.3, 0.25, 0.15]
  tau_max: [1.0, 1.0, 1.0]
  tau_min: [1.0, 1.0, 1.0]

dsc:
  kb1: [0.5, 0.5, 0.5]
  kb2: [0.1, 0.1, 0.1]

sim:
  Ts: 0.002         # 500 Hz: 3 commands + 3 encoder frames per cycle ≈ 41 % of a 1 Mbit/s bus
  horizon: 60.0

motors:
  protocol: odrive
  odrive:
    node_ids: [0, 1, 2]
    gear_ratio: [1.0, 1.0, 1.0]
    direction: [1, 1, 1]

bus:
  interface: socketcan
  channel: can0
  bitrate: 1000000

loop:
  clock: realtime
  sched_fifo: true  # needs root or CAP_SYS_NICE; a warning (not an error) where not permitted
  priority: 80
  mlockall: true
  gc_freeze: true

estimator:
  encoder_cpr: 8192
  angle_sigma: 0.002

safety:
  feedback_timeout_s: 0.02   # 10 periods: an encoder frame is due every 2 ms
  stop_cycles: 10
