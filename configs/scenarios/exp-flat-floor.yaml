# Section 7.2.1: flat floor, one camera down, v* = 0.3 m/s, ω* = 0.2 1/s (d* = 1.5 m), 25 Hz.
# ωn = 1 rad/s, ζ = 0.8, m = 3 kg: kP = 22.5 N·s, kD = 7.2 N·s.
name: exp-flat-floor
description: "§7.2.1: flat floor, camera down, d* = 1.5 m"
duration_s: 60
seed: 721
settle_after_s: 40
world:
  shapes:
    - {kind: flat_ground, half_size_m: 100.0, seed: 721}
initial: {p_ned_m: [0.0, 0.0, -1.0], v_ned_m_s: [0.0, 0.0, 0.0]}
controller:
  law: known_normal
  apertures: [{direction: down, theta0_deg: 20}]
  v_star_m_s: 0.3
  d_star_m: 1.5
  k_p: 22.5
  k_d: 7.2
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
  rate_hz: 25
expect: {final_d_rel_err_max: 0.03}
