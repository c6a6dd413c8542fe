# Fig 7: one aperture, known normal (law 15), 25 % slope, v* = 0.5 m/s, ω* = 0.1 1/s (d* = 5 m).
# Gains from the linearised loop m d̈ = −(kP ω*/d*) Δd − (kD/d*) ḋ with ωn = 0.5 rad/s, ζ = 0.8,
# m = 3 kg: kP = m d* ωn²/ω* = 37.5 N·s, kD = 2 ζ ωn m d* = 12 N·s.
name: fig7-known-normal-ramp
description: "Fig 7: one aperture, known normal, 25 % ramp, d* = 5 m"
duration_s: 160
seed: 7
settle_after_s: 120
world:
  shapes:
    - {kind: ramp, x0_m: 20.0, percent: 25.0, x_max_m: 300.0, seed: 7}
initial: {p_ned_m: [0.0, 0.0, -4.0], v_ned_m_s: [0.5, 0.0, 0.0]}
controller:
  law: known_normal
  apertures: [{direction: down, theta0_deg: 20}]
  v_star_m_s: 0.5
  d_star_m: 5.0
  k_p: 37.5
  k_d: 12.0
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
expect: {final_d_rel_err_max: 0.03}
