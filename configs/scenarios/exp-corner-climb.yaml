# Section 7.2.3: a frontal obstacle climbed over with two cameras (down, forward), law 35,
# v* = 0.4 m/s, ω* = 0.5 1/s (d* = 0.8 m), kP > 0.5 kD. ωn = 1.5 rad/s, ζ = 0.8, m = 3 kg:
# kP = 10.8 N·s, kD = 5.76 N·s. The paper's X4-flyer is small: vehicle radius 0.2 m.
# With only these two apertures an obstacle taller than about d* is not cleared: level with its
# top edge neither cap sees it, the floor far below reads as a long pseudo-distance and the law
# descends onto the edge. exp-corner-climb-tall adds an aperture looking forward-down.
name: exp-corner-climb
description: "§7.2.3: climb over a 0.6 m frontal obstacle, apertures down and forward, d* = 0.8 m"
duration_s: 60
seed: 723
world:
  shapes:
    - {kind: room_corner, front_x_m: 6.0, front_height_m: 0.6, x_max_m: 200.0, seed: 723}
vehicle: {radius_m: 0.2}
initial: {p_ned_m: [0.0, 0.0, -0.8], v_ned_m_s: [0.4, 0.0, 0.0]}
controller:
  law: multi_aperture
  apertures: [{direction: down, theta0_deg: 20}, {direction: forward, theta0_deg: 20}]
  v_star_m_s: 0.4
  d_star_m: 0.8
  k_p: 10.8
  k_d: 5.76
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
