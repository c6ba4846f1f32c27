# robotd configuration: the working default for the robot. `robotd check-config config.yaml` validates it and
# prints the effective configuration; unknown keys are errors (exit status 78, naming the key).

robot_id: robot1              # Zenoh keys are robotd/<robot_id>/...

camera:
  driver: picamera2           # picamera2 (the robot) | replay (camera.recording) | sim (renders camera.sim live)
  width: 320                  # output size: the Y plane of a YUV420 stream
  height: 240
  fps: 58.92                  # through FrameDurationLimits: the most the stock OV5647 driver's 640x480 mode gives;
                              # more is asked at the mode's maximum (logged), and health judges against that
  sensor_size: [640, 480]     # the sensor mode (OV5647: 640x480 @ 58.92, 1296x972 @ 43-46, 1920x1080 @ 31-33)
  exposure_us: 2000           # fixed: the illuminator, not auto-exposure, sets the brightness
  analogue_gain: 2.0
  calibration:                # at the output size; OV5647 with the 3.6 mm lens (53.5° across)
    intrinsics: {fx: 317.4, fy: 317.4, cx: 159.5, cy: 119.5}
    distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
    mount: {x_m: 0.12, y_m: 0.0, height_m: 0.20, pitch_rad: 0.0, yaw_rad: 0.0}
    readout_s: 0.01616        # rolling-shutter readout, top row to bottom row: the stock OV5647 640x480 mode's
                              # (480 rows x 1852 px / 55 MHz; another sensor_size reads otherwise). It also moves
                              # picamera2's first-row SensorTimestamp to the middle row, where the model times frames
  sim: {scenario: patrol, texture: gravel, seed: 0, speed_scale: 1.0, all_effects: true}
  recording: null             # the replay driver's robotd-recording/1 directory...
  replay_loops: 1             # ...played this many times over (soak tests)
  stall_timeout_s: 0.25       # no frame this long: health degraded and the capture is restarted
  faults: []                  # drills and tests only, e.g. [{at_s: 5, kind: stall, duration_s: 2}] (or kind: fail)

encoder:
  driver: gpio                # gpio (ACE-128 on 8 inputs) | serial (microcontroller) | replay | sim | none
  pins: [5, 6, 12, 13, 16, 19, 20, 26]   # BCM numbers of contacts P1..P8 (pulled up, active-low)
  poll_hz: 500
  port: /dev/ttyACM0          # for driver: serial; any pyserial URL
  baudrate: 115200
  counts_per_rev: 128
  wheel_diameter_m: 0.058     # 182.21 mm around: 1.42 mm a count
  latency_s: 0.0              # s a sample is stamped after the wheel was read: 0 for gpio; serial: the line's
                              # transmission and the USB adapter's latency (`robotd calibrate --distance` measures it)

imu:
  driver: none                # none | i2c | serial ($IMU lines on the encoder's port) | replay | sim
  bus: 1                      # i2c: /dev/i2c-1
  address: null               # i2c: null finds it at 0x68, 0x69 (MPU-6050/6500/9250) or 0x6A, 0x6B (LSM6DS3/DSOX)
  rate_hz: 200
  gyro_range_dps: 500
  accel_range_g: 4
  mount: {roll_rad: 0.0, pitch_rad: 0.0, yaw_rad: 0.0}   # the IMU's axes in the base frame (REP-103)
  gyro_bias_rps: 0.0          # yaw rate read standing still, and the gyro's turn over the true one
  gyro_scale: 1.0             # (`robotd calibrate --imu`): where the fusion starts; it keeps learning both
  latency_s: 0.0              # s the samples are stamped after the motion (filter delay, a polled sample's age;
                              # an MPU-6050 at 200 Hz: about 5 ms): where the fusion starts; it keeps learning it

illuminator:
  pin: 18                     # BCM; the MOSFET's gate (hardware PWM on 12, 13, 18, 19)
  band: [100.0, 140.0]        # mean grey level to hold
  max_duty: 0.8               # heat ceiling for the 15 x 1 W LEDs
  start_duty: 0.5
  frequency_hz: 1000.0
  mock: false                 # true: gpiozero's MockFactory instead of a real pin

worker:
  ring_slots: 32              # frames in the shared-memory ring the worker may fall behind: 0.54 s at 58.9 fps
  max_failures: 5             # a worker that dies this often...
  failure_window_s: 60.0      # ...within this long is left down: health says failed (restarts back off meanwhile)

health:
  period_s: 1.0

estimator:
  name: keyframe              # keyframe (default) | ksigma (the ARES paper's method) | baseline (plain OpenCV)
  keyframe:                   # every key is optional; these are the defaults docs/benchmarks.md measured
    max_features: 128         # Shi-Tomasi features per keyframe, all tracked on the frame that becomes the next
    between_features: 24      # ...and the strongest this many on the frames between
    window_px: 9              # Lucas–Kanade window (odd)
    fb_threshold_px: 0.3      # forward–backward disagreement that rejects a track
    ransac_threshold_px: 0.8
    renew_below: 0.5          # new keyframe when fewer than this share of its features are inliers...
    max_travel_frac: 0.15     # ...or after this share of the image's short side of travel...
    max_keyframe_yaw_rad: 0.15  # ...or this much rotation
    footprint_ratio: 1.3      # detect where a pixel's floor footprint is at most this x the finest
    flat_field: true          # divide out the LED hot spot and vignetting
    deformation_bias: true    # take off the bias LK gets from a deformed or brightened template (docs/estimator.md)
    curl_gain_sigma: 0.01     # learn the turns a leaning chassis makes the flow read (0: off; docs/estimator.md)
  fusion:                     # the fusion's noise model (docs/estimator.md); every key optional, some defaults shown
    flow_yaw_walk_rad: 0.0003 # the chain's heading walk per √m beyond its fits' own (slow, sharp floor)...
    flow_yaw_motion_rad: 0.02 # ...and more as the floor moves more than flow_motion_free_m (0.003 m) a frame
    flow_weak_quality: 0.2    # fits below this quality (and fits against their keyframe) count for less
    return_quality: 0.6       # after a dropout the floor's fits are chained again after this quality...
    return_frames: 3          # ...this many times in a row
    wheel_scale_sigma: 0.005  # the wheel's circumference known to this share (dead reckoning)
    wheel_under_pitch: true   # with an IMU: the wheel carries the distance while the chassis pitches (docs/estimator.md)
    view_from_tilt: true      # with an IMU: the pose takes out the view's shift by the chassis' pitch and roll...
    tilt_pivot_height_m: null # ...about a point this high above the rear axle (null: the camera's height)
    dropout_curvature_sigma: 0.005  # 1/m per √m a held steering may wander through a dropout without a gyro
    gyro_noise_rps_rthz: 1.5e-4     # the gyro's rate noise density (data sheet), with margin
    gyro_bias_sigma_rps: 0.01       # its bias before it is learnt (0.57 °/s; a first standstill tells more)
    gyro_bias_walk_rps_rts: 2.0e-4  # how fast the bias wanders (a chip warming up after power-on)
    gyro_scale_sigma: 0.02          # its scale before it is learnt (an MPU-6050: ±3 %; 0.01 once calibrated)
    slip_window_s: 0.15       # wheel and floor distances compared over this window...
    slip_tol_m: 0.004         # ...may differ by this...
    slip_tol_frac: 0.1        # ...plus this share of the distance before it is a slip
  online_scale: true          # correct the flow's scale by the wheel once it is off by > 1 % (health: flow_scale)

control:
  # Local Unix socket for `robotd record` (never the network); made by systemd's RuntimeDirectory=robotd.
  # null: no socket.
  socket: /run/robotd/control.sock

ros2:                         # ROS 2 topics in rmw_zenoh's format, straight from the daemon (no ROS on the robot)
  enabled: false
  domain_id: 0
  namespace: ""               # e.g. /robot1
  node_name: robotd
  distro: jazzy               # jazzy (RIHS01 type hashes, Jazzy and later) | humble (TypeHashNotSupported)
  odom_topic: /odom           # nav_msgs/msg/Odometry, one per pose, with the filter's covariance
  tf_topic: /tf               # odom -> base_link per pose; base_link -> camera_link (and imu_link) once a second
  imu_topic: /imu             # sensor_msgs/msg/Imu when there is an IMU
  frames: {odom: odom, base_link: base_link, camera: camera_link, imu: imu_link}

preview:                      # robotd/<id>/image: the latest frame as JPEG, only while someone subscribes
  hz: 2.0                     # at most this many a second
  jpeg_quality: 80

# Passed to zenoh unchanged as its own configuration (mode, endpoints, TLS, access control). A peer with the
# defaults finds the fleet's router or laptops by multicast scouting on the robot's network.
zenoh:
  mode: peer
