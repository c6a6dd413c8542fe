# Fig 8: one aperture always pointing down (unknown normal, law 21) over a 56° slope.
# Lemma 1: d → χ d*, closer to the surface as the slope grows; kD/kP = 0.32 is within (25) up to 56°.
name: fig8-slope-56
description: "Fig 8: camera down, unknown 56° slope, d* = 5 m"
duration_s: 120
seed: 56
settle_after_s: 90
world:
  shapes:
    - {kind: ramp, x0_m: 10.0, angle_rad: 0.977384, x_max_m: 300.0, seed: 56}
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
