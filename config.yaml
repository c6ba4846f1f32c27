# robotd configuration: the working default for the robot. `robotd check-config config.yaml` validates it and
# prints the effective configuration; unknown keys are errors.

robot_id: robot1          # Zenoh keys are robotd/<robot_id>/...

estimator:
  name: keyframe          # keyframe (default) | ksigma (the ARES paper's method) | baseline (plain OpenCV)
  keyframe:
    max_features: 64      # Shi-Tomasi features per keyframe
    window_px: 9          # Lucas–Kanade window
    fb_threshold_px: 0.3  # forward–backward disagreement that rejects a track
    ransac_threshold_px: 0.8
    max_keyframe_yaw_rad: 0.15
    flat_field: true      # divide out the LED hot spot and vignetting

# Passed to zenoh unchanged as its own configuration (mode, endpoints, TLS, access control).
zenoh:
  mode: peer
