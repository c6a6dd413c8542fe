# A small gain campaign for the tests: 4 candidates × 4 variations = 16 flights of 12 s.
# Candidate 2 (kD/kP = 0.005) is outside Lemma 1's lower bound on the 26° slope (λ tan 26° = 0.015);
# candidate 3 (kD/kP = 2) is outside its upper bound there and collides (χ < 0).
name: small-gains
base_scenario: exp-ramp-25
duration_s: 12
settle_after_s: 8
candidates:
  - {k_p: 22.5, k_d: 7.2}
  - {k_p: 22.5, k_d: 2.0}
  - {k_p: 24.0, k_d: 0.12}
  - {k_p: 12.0, k_d: 24.0}
variations:
  slopes_deg: [10, 26]
  ramp_x0_m: 0.5
  speeds_m_s: [0.45]
  latency_s: [0.0, 0.08]
  seeds: [3]
held_back:
  - {slope_deg: 18, speed_m_s: 0.4, seed: 5, duration_s: 12}
