# The mock cell: a simulated UR5e over a simulated four-receiver plate. This is the embedded default
# config (used when --config is not given). Units are in the key names: mm, deg, s.
name: mock-cell

robot:
  type: mock
  model: ur5e
  start_joints_deg: [-0.42, -95.45, 89.01, -83.56, -90.0, -0.42]   # tip ~350 mm above the plate centre
  initial_tcp_mm: [0, 0, 180]      # the TCP the controller holds before the run
  joint_limits_deg:
    - [-360, -360, -180, -360, -360, -360]
    - [360, 360, 180, 360, 360, 360]

rig:
  type: mock
  receivers_mm: [[0, 0, 0], [400, 0, 0], [0, 400, 0], [400, 400, 0]]
  bursts: 8
  beam_half_angle_deg: 65      # wide-angle 40 kHz emitter
  range_mm: [80, 900]
  temperature: {source: rig, accuracy_degc: 0.5}
  speed_of_sound: {model: linear}

tool:
  nominal_tcp_mm: [0, 0, 180]      # start value: the tool drawing, or the last calibration
  emitter_offset_mm: [0, 0, 0]     # TCP minus the emitter's acoustic centre, flange axes
  beam_axis: [0, 0, 1]             # the emitter fires along flange +z

plan:
  poses: auto              # as many as target_sigma_mm needs, between min_poses and max_poses
  min_poses: 10
  max_poses: 24
  target_sigma_mm: 0.1
  max_tilt_deg: 30
  height_mm: 350
  clearance_mm: 150
  holdout_poses: 2
  replan_after: 6

motion:
  joint_speed_deg_s: 45
  joint_accel_deg_s2: 90
  settle_window_s: 0.2
  settle_tolerance_deg: 0.005

safety:
  max_joint_speed_deg_s: 60
  max_joint_accel_deg_s2: 150
  envelope_min_mm: [-900, -700, 50]
  envelope_max_mm: [0, 500, 1000]

gates:
  max_sigma_mm: 0.3
  max_residual_rms_s: 5.0e-6
  max_rejected_fraction: 0.25
  max_holdout_error_mm: 1.0
  # tools of two or three emitters (tool frames) also gate their axis and roll (one sigma):
  # max_axis_sigma_deg: 0.5
  # max_roll_sigma_deg: 1.0

storage:
  capture_dir: runs
  history_db: runs/history.sqlite

simulation:
  true_tcp_mm: [1.5, -2.0, 182.0]
  rig_pose: {xyz_mm: [-650, -330, 0], rpy_deg: [0.3, -0.2, 1.0]}
  temperature_degc: 22.0
  humidity_rh: 0.45
  sensor_bias_degc: 0.5
  latency_s: [9.0e-6, 11.0e-6, 10.0e-6, 8.0e-6]
  tof_noise_s: 1.0e-6
  cycle_skip_rate: 0.02
  dropout_rate: 0.01
  seed: 7
