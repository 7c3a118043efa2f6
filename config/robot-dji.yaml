# A real robot with three DJI RoboMaster M3508 motors on C620 ESCs (ids 1, 2, 3) on can0, the BLF controller
# at 1 kHz (the C620's own feedback rate).
#
# Start from here: measure your robot's m, Iv, Iw, r, L, k for `robot:`; set the ESC ids and directions in
# `motors.dji:`; the gear ratio is the M3508's 3591/187 (times any extra reduction to the wheel). Every key is
# in the README's configuration reference (`omr describe-config`); unknown keys are errors.
#
# The C620 needs no set-up over CAN: it applies every current command it gets and drops to zero current about
# 100 ms after the last one. Set each ESC's id (1..8) in its ID-setting mode (its green LED blinks the id).
#
# Bring the bus up:   sudo ip link set can0 up type can bitrate 1000000 restart-ms 100
# Check the file:     omr check-config config/robot-dji.yaml
# See the ESCs:       omr probe --config config/robot-dji.yaml
# One wheel, gently:  omr spin --config config/robot-dji.yaml --wheel 0 --torque 0.05 --seconds 2
# Run:                omr run --config config/robot-dji.yaml --duration 60
# Without a robot:    omr plant --config config/robot-dji.yaml --bus socketcan --channel vcan0 (README)

robot:              # the controller's NOMINAL model: measure yours (friction is learnt by the network)
  m: 10.0
  Iv: 20.0
  Iw: 0.10
  r: 0.10
  L: 0.50
  k: 1.0

initial:
  x1: [0.0, 0.0, 0.0]
  x2: [0.0, 0.0, 0.0]

reference:
  kind: sinusoid
  sinusoid:
    amplitude: [0.5, 0.5, 0.3]
    frequency: [0.1, 0.1, 0.1]

constraints:
  kc1: [1.0, 1.0, 0.8]
  kc2: [0.3, 0.25, 0.15]
  tau_max: [1.0, 1.0, 1.0]    # N·m at the wheel (after the 19:1 gearbox: ~3.3 A of the C620's 20 A)
  tau_min: [1.0, 1.0, 1.0]

dsc:
  kb1: [0.5, 0.5, 0.5]
  kb2: [0.1, 0.1, 0.1]

sim:
  Ts: 0.001         # 1 kHz: one 0x200 command + 3 feedback frames per cycle ≈ 54 % of a 1 Mbit/s bus
  horizon: 60.0
  trace_every: 10

motors:
  protocol: dji
  dji:
    node_ids: [1, 2, 3]                          # ESC id of wheel 0, 1, 2
    gear_ratio: [19.2032, 19.2032, 19.2032]      # M3508: 3591/187 rotor revolutions per output revolution
    direction: [1, 1, 1]
    torque_constant: [0.0156224, 0.0156224, 0.0156224]  # N·m/A at the rotor (0.3 N·m/A at the output)

bus:
  interface: socketcan
  channel: can0
  bitrate: 1000000

loop:
  clock: realtime
  sched_fifo: true
  priority: 80
  mlockall: true
  gc_freeze: true
  cpus: []

estimator:
  encoder_cpr: 8192          # the C620 reports 8192 counts per rotor revolution
  angle_sigma: 0.002

safety:
  feedback_timeout_s: 0.02   # 20 periods: feedback is due every 1 ms
  stop_cycles: 20            # 20 ms of zero current before the loop ends
  startup_timeout_s: 2.0

hil:                # only for `omr plant` / `omr hil` with this file: the emulated ESCs
  encoder_rate_hz: 1000.0    # the C620 feedback rate
  watchdog_timeout_s: 0.1    # the C620's command timeout
