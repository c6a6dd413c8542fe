# Remark 3: a 4 m corridor seen by two opposite apertures (left, right). The pseudo-distance is
# d = d1 d2 / |d1 − d2|: d = d* = 3 m has two symmetric solutions, 1.394 m from either wall;
# starting nearer the left wall the vehicle settles on that side. ωn = 0.7, ζ = 0.8, m = 3 kg.
name: corridor-left
description: "Remark 3: 4 m corridor, apertures left and right, start nearer the left wall"
duration_s: 60
seed: 6
settle_after_s: 40
world:
  shapes:
    - {kind: corridor, width_m: 4.0, seed: 6}
initial: {p_ned_m: [0.0, -0.8, -1.5], v_ned_m_s: [0.5, 0.0, 0.0]}
controller:
  law: multi_aperture
  apertures: [{direction: left, theta0_deg: 20}, {direction: right, theta0_deg: 20}]
  v_star_m_s: 0.5
  d_star_m: 3.0
  k_p: 26.5
  k_d: 10.1
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37  # what the companion believes; the true rotor drag is 0.39 in-plane, 0.36 axial
cameras:
  - {name: down, mount: down, hfov_deg: 70}
  - {name: left, mount: left, hfov_deg: 70}
  - {name: right, mount: right, hfov_deg: 70}
