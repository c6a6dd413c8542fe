# Example for a real PX4 vehicle (0.85 kg, two 640×480 cameras on V4L2, telemetry on a UART).
# Calibrate the cameras (OpenCV) and measure their latency (companion tune latency) before flying.
vehicle:
  mass_kg: 0.85
  hover_throttle: 0.42  # MPC_THR_HOVER as learnt in flight
  tilt_max_deg: 25
  rotor_drag_1_s: 0.35  # fit from a constant-tilt flight: g·tan(tilt)/speed
  vertical_drag_1_s: 0.3
cameras:
  - name: down
    source: "v4l2:///dev/video0"
    width_px: 640
    height_px: 480
    fx_px: 457.0
    fy_px: 457.0
    cx_px: 319.5
    cy_px: 239.5
    distortion: [-0.28, 0.07, 0.0, 0.0, 0.0]
    mount: down
    latency_s: 0.045
  - {name: forward, source: "v4l2:///dev/video2", width_px: 640, height_px: 480, hfov_deg: 70, mount: forward, latency_s: 0.045}
apertures:
  - {camera: down, direction: down, theta0_deg: 20}
  - {camera: forward, direction: forward, theta0_deg: 20}
law:
  kind: multi_aperture
  v_star_m_s: 0.4
  d_star_m: 0.8
  k_p: 3.1
  k_d: 1.6
  k_v: 3.0
  k_vi: 1.5
autopilot:
  flavour: px4
  # MAVSDK and the companion's own link cannot share the UART: mavlink-router splits /dev/ttyAMA0
  # into two UDP endpoints, one each (README, "One UART, two endpoints"); check-config refuses a
  # PX4 config whose two would open one serial port
  url: "udpin://127.0.0.1:14540"
  mavsdk_url: "udpin://127.0.0.1:14541"
  signing_key_file: $CREDENTIALS_DIRECTORY/signing-key  # the unit's LoadCredential of /etc/companion/mavlink.key
  # how long PX4 flies the last setpoint alone after a link loss: set COM_OF_LOSS_T = 0.5 yourself;
  # the companion refuses to fly with a longer one (or lowers it with allow_set_setpoint_timeout: true)
  max_setpoint_timeout_s: 0.5
# Engage when the pilot or the GCS selects OFFBOARD; any other mode ends control at once.
# PX4 takes OFFBOARD only while setpoints stream: the companion streams a level hold while it
# waits, healthy, and never asks for OFFBOARD itself.
# Or an RC switch (the companion switches the mode itself): {trigger: rc, rc_channel: 7, rc_threshold_us: 1700}
# or the GCS: {trigger: command} (MAV_CMD_NAV_GUIDED_ENABLE, param1 1/0, to component 191).
# Never at_start on a vehicle: it engages as soon as the inputs are healthy.
engage: {trigger: mode}
# Reactions: hold (level, hover thrust), climb (level, climb_rate_m_s), hand_back (ALTCTL, else land).
# A hold or climb lasting hand_back_after_s hands back; link loss (no HEARTBEAT for link_loss_s)
# with hand_back stops the setpoints so that the autopilot's own failsafe acts.
guard:
  min_clearance_m: 0.3
  clearance_min_speed_m_s: 0.1  # slower along the terrain, the pseudo-distance measures nothing
  no_flow: hold  # no texture, too few inliers, out of view
  stale_input: hand_back  # IMU older than stale_imu_s (0.1 s), camera than stale_camera_s (0.3 s)
  low_clearance: climb
  non_finite: hand_back
  link_loss: hand_back
  link_loss_s: 2.0
  climb_rate_m_s: 0.5
  hand_back_after_s: 2.0
imu:
  noise: estimated  # measured from the samples (the airframe's vibration), the densities its floor
  gyro_noise_density_rad_s_rt_hz: 4.9e-5  # the IMU's datasheet
  accel_noise_density_m_s2_rt_hz: 6.9e-4
record: {directory: /var/lib/companion/logs, max_bytes: 8000000000}
