# Fig 9: camera down, forward speed oscillating between 0.4 and 0.6 m/s, bounded flow noise with
# ω*/b_max = 2 (b_max = 0.05 1/s on each component), over the 25 % ramp with its normal unknown.
name: fig9-speed-and-noise
description: "Fig 9: camera down, v* in 0.4–0.6 m/s, flow noise ω*/b_max = 2"
duration_s: 120
seed: 9
settle_after_s: 90
world:
  shapes:
    - {kind: ramp, x0_m: 15.0, percent: 25.0, x_max_m: 300.0, seed: 9}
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
  flow_noise_max_1_s: 0.05
  forward_speed_swing_m_s: 0.1
  forward_speed_period_s: 20.0
