# The companion against the SITL substitute's emulated ardupilot (companion-sitl serve ... --frames-port 5600).
# The vehicle is the SITL's default 3 kg frame; the law and gains are those of configs/scenarios/exp-ramp-25.yaml.
vehicle:
  mass_kg: 3.0
  hover_throttle: 0.365
  tilt_max_deg: 35
  rotor_drag_1_s: 0.39
  vertical_drag_1_s: 0.36
  # against the real ArduCopter SITL (README "### ArduCopter SITL"): hover_throttle from its
  # MOT_THST_HOVER after a minute aloft, rotor_drag_1_s its EK3_DRAG_MCOEF (0.209) and
  # drag_ballistic_coef_kg_m2 its EK3_DRAG_BCOEF (17.209), the pair it prints at start
cameras:
  - {name: down, source: "sitl://127.0.0.1:5600", width_px: 160, height_px: 120, hfov_deg: 70, mount: down, rate_hz: 25}
  - {name: forward, source: "sitl://127.0.0.1:5600", width_px: 160, height_px: 120, hfov_deg: 70, mount: forward, rate_hz: 25}
apertures:
  - {camera: down, direction: down, theta0_deg: 20}
law:
  kind: unknown_normal
  v_star_m_s: 0.3
  d_star_m: 1.5
  k_p: 22.5
  k_d: 7.2
  k_v: 10.0
  k_vi: 5.0
autopilot:
  flavour: ardupilot
  url: "udpin://127.0.0.1:14550"
  allow_set_guid_options: true  # the SITL: let the adapter set GUID_OPTIONS bit 3 (thrust as throttle)
  allow_set_setpoint_timeout: true  # the SITL: let it lower GUID_TIMEOUT (3 s) to max_setpoint_timeout_s
# at_start engages once healthy and exits when control ends: for the SITL only. A vehicle uses
# mode (the pilot or GCS selects GUIDED_NOGPS), rc (rc_channel, rc_threshold_us) or command
# (MAV_CMD_NAV_GUIDED_ENABLE to the companion's component); see the vehicle examples.
engage: {trigger: at_start}
record: {directory: out/logs}
