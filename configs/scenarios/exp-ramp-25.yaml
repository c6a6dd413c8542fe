# Section 7.2.2 (and make demo): ground then a 25 % ramp, camera down, normal unknown (law 21),
# v* = 0.3 m/s, ω* = 0.2 1/s (d* = 1.5 m). Lemma 1: (25) gives 2.67 > kD/kP > 0.0075, here 0.32;
# on the ramp d settles at χ d* < d*.
name: exp-ramp-25
description: "§7.2.2: 25 % ramp, camera down, normal unknown, d* = 1.5 m"
duration_s: 90
seed: 722
settle_after_s: 60
world:
  shapes:
    - {kind: ramp, x0_m: 6.0, percent: 25.0, x_max_m: 200.0, seed: 722}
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
