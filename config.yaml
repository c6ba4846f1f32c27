# robotd configuration: the working default for the robot. `robotd check-config config.yaml` validates it and
# prints the effective configuration; unknown keys are errors (exit status 78, naming the key).

robot_id: robot1            # Zenoh keys are robotd/<robot_id>/...

estimator:
  name: keyframe            # keyframe (default) | ksigma (the ARES paper's method) | baseline (plain OpenCV)
  keyframe:                 # every key is optional; these are the defaults the README's benchmarks measured
    max_features: 64        # Shi-Tomasi features per keyframe
    window_px: 9            # Lucas–Kanade window
    fb_threshold_px: 0.3    # forward–backward disagreement that rejects a track
    ransac_threshold_px: 0.8
    renew_below: 0.5        # new keyframe when fewer than this share of its features are inliers...
    max_travel_frac: 0.15   # ...or after this share of the image's short side of travel...
    max_keyframe_yaw_rad: 0.15  # ...or this much rotation
    footprint_ratio: 1.3    # detect where a pixel's floor footprint is at most this × the finest
    flat_field: true        # divide out the LED hot spot and vignetting

# Passed to zenoh unchanged as its own configuration (mode, endpoints, TLS, access control).
zenoh:
  mode: peer
