# Issue 16 item 3: a 60° hill under the shipped gains (configs/sitl-ardupilot.yaml: unknown normal,
# kD/kP = 0.32, d* = 1.5 m). (25) holds up to 67.9°, but χ = 0.13 there: the law alone would settle
# at χ d* = 0.19 m, inside the vehicle's 0.25 m radius. The companion estimates the slope and
# schedules kD/kP (and d*) so that χ d* clears its radius and the guard's floor.
name: slope-60-default-gains
description: "a 60° slope beyond the shipped gains' cover, camera down, d* = 1.5 m"
duration_s: 45
seed: 1660
settle_after_s: 35
world:
  shapes:
    - {kind: ramp, x0_m: 3.0, angle_rad: 1.047198, x_max_m: 300.0, seed: 1660}
initial: {p_ned_m: [0.0, 0.0, -1.5], v_ned_m_s: [0.3, 0.0, 0.0]}
controller:
  law: unknown_normal
  apertures: [{direction: down, theta0_deg: 20}]
  v_star_m_s: 0.3
  d_star_m: 1.5
  k_p: 22.5
  k_d: 7.2
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
companion:
  slope: {vehicle_radius_m: 0.25}
