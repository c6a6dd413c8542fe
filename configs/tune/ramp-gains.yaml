# Gain search around §7.2.2's set-up (exp-ramp-25: camera down, normal unknown, d* = 1.5 m, θ0 = 20°).
# 10 candidates (kP × kD) × 40 variations (5 slopes × 2 speeds × 2 latencies × 2 hover-throttle errors)
# = 400 lockstep flights of 30 s: `make campaign`, or `companion tune gains configs/tune/ramp-gains.yaml`.
# kD/kP spans 0.005 … 2: the smallest ratios fall below Lemma 1's lower bound λ tan α̃e on the steeper
# slopes, the largest above its upper bound (2/3)(cot α̃e + λ tan α̃e) at 30° (and χ d* < the radius).
name: ramp-gains
description: "kP × kD over ramps of 0–30°, two speeds, flow latency and hover-throttle error"
base_scenario: exp-ramp-25
duration_s: 30
settle_after_s: 20
grid:
  k_p: [12.0, 24.0]
  k_d: [0.12, 0.6, 2.4, 7.2, 24.0]
variations:
  slopes_deg: [0, 12, 20, 26, 30]
  ramp_x0_m: 2.0
  speeds_m_s: [0.3, 0.45]
  flow_noise_max_1_s: [0.02]
  latency_s: [0.0, 0.08]
  hover_throttle_error: [0.0, 0.05]
  seeds: [1]
# flown by the best candidate once the campaign is ranked (never part of the score)
held_back:
  - {scenario: exp-ramp-25}  # the 25 % ramp (14°) as shipped: 90 s
  - {scenario: steps-camera-down}  # four 0.3 m risers
  - {slope_deg: 23, speed_m_s: 0.4, flow_noise_max_1_s: 0.05, latency_s: 0.06, hover_throttle_error: 0.03, seed: 99, duration_s: 60}
  - {slope_deg: 33, speed_m_s: 0.35, seed: 7, duration_s: 45}  # steeper than any in the campaign
scoring: {clearance: 1.0, rms: 1.0, settling: 0.5, saturation: 1.0, settle_band: 0.05}
