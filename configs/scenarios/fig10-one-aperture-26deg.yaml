# Fig 10: 26° slope, v* = 0.5 m/s, ω* = 0.1 1/s (d* = 5 m), one aperture down.
name: fig10-one-aperture-26deg
description: "Fig 10: 26° slope, one aperture down"
duration_s: 140
seed: 10
settle_after_s: 100
world:
  shapes:
    - {kind: ramp, x0_m: 10.0, angle_rad: 0.453786, x_max_m: 300.0, seed: 10}
initial: {p_ned_m: [0.0, 0.0, -5.0], v_ned_m_s: [0.5, 0.0, 0.0]}
controller:
  law: unknown_normal
  apertures: [{direction: down, theta0_deg: 20}]
  v_star_m_s: 0.5
  d_star_m: 5.0
  k_p: 37.5
  k_d: 12.0
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
