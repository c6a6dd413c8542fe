# Steps: four 0.3 m risers 2 m apart, camera down, normal unknown (law 21). Each riser is a
# sudden change of d; the divergent flow damps the climb onto each tread.
name: steps-camera-down
description: "four 0.3 m steps, camera down, d* = 1.5 m"
duration_s: 60
seed: 5
settle_after_s: 45
world:
  shapes:
    - {kind: steps, x0_m: 5.0, n_steps: 4, rise_m: 0.3, run_m: 2.0, seed: 5}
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
