# Fig 11: corner of a room (floor, front wall, side wall), three orthogonal apertures (down,
# forward, right), law 35 with kP = 3 kD, v* = 0.5 m/s, ω* = 0.1 1/s (d* = 5 m); heading into the corner, 45°.
name: fig11-corner-b
description: "Fig 11: room corner, three apertures, heading into the corner, 45°"
duration_s: 120
seed: 11
world:
  shapes:
    - {kind: room_corner, front_x_m: 25.0, side_y_m: 12.0, wall_height_m: 60.0, seed: 11}
initial: {p_ned_m: [0.0, 0.0, -5.0], v_ned_m_s: [0.35, 0.35, 0.0], yaw_deg: 45}
controller:
  law: multi_aperture
  apertures: [{direction: down, theta0_deg: 20}, {direction: [1.0, 0.0, 0.0], theta0_deg: 20}, {direction: [0.0, 1.0, 0.0], theta0_deg: 20}]
  v_star_m_s: 0.5
  d_star_m: 5.0
  k_p: 36.0
  k_d: 12.0
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
cameras:
  - {name: down, mount: down, hfov_deg: 70}
  - {name: forward, mount: forward, hfov_deg: 130}
  - {name: right, mount: right, hfov_deg: 130}
