# Proposition 1 in flight: a hard dive at the floor (1.5 m up, 3 m/s down). The paper's law keeps
# d > 0 from any start (L = m ḋ²/2 + kP v* g(d/d*) cannot grow); the linear baseline with the same
# small-signal gains hits the floor (companion-sitl fly dive-flat-floor --lockstep --controller baseline).
name: dive-flat-floor
description: "Prop 1: a 3 m/s dive at the floor from 1.5 m, camera down, d* = 1.5 m"
duration_s: 30
seed: 11
settle_after_s: 20
world:
  shapes:
    - {kind: flat_ground, half_size_m: 100.0, seed: 11}
initial: {p_ned_m: [0.0, 0.0, -1.5], v_ned_m_s: [0.3, 0.0, 3.0]}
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
