# Section 7.2.3 extended: a frontal obstacle of about 2 d*, law 35 with a third aperture looking
# 45° forward-down (it sees the top edge that the down and forward caps miss),
# v* = 0.4 m/s, ω* = 0.5 1/s (d* = 0.8 m), kP > 0.5 kD. ωn = 1.5 rad/s, ζ = 0.8, m = 3 kg:
# kP = 10.8 N·s, kD = 5.76 N·s. The paper's X4-flyer is small: vehicle radius 0.2 m.
name: exp-corner-climb-tall
description: "§7.2.3 extended: a 1.5 m obstacle, apertures down, forward and 45° forward-down"
duration_s: 60
seed: 723
world:
  shapes:
    - {kind: room_corner, front_x_m: 6.0, front_height_m: 1.5, x_max_m: 200.0, seed: 723}
vehicle: {radius_m: 0.2}
initial: {p_ned_m: [0.0, 0.0, -0.8], v_ned_m_s: [0.4, 0.0, 0.0]}
controller:
  law: multi_aperture
  apertures: [{direction: down, theta0_deg: 20}, {direction: forward, theta0_deg: 20}, {direction: [0.7071, 0.0, 0.7071], theta0_deg: 20}]
  v_star_m_s: 0.4
  d_star_m: 0.8
  k_p: 10.8
  k_d: 5.76
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
cameras:  # the third aperture needs a camera that sees 45° forward-down
  - {name: down, mount: down, hfov_deg: 70}
  - {name: forward, mount: forward, hfov_deg: 70}
  - {name: forward_down, mount: forward_down, hfov_deg: 70}
