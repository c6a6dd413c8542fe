# The flat floor of §7.2.1 with faults declared in the file (sitl/faults.py): a 1 s camera dropout,
# 10 % MAVLink packet loss for 3 s and a 1 − cos wind gust. Oracle flights see only the gust;
# `companion-sitl fault-matrix` and sitl.guarded.fly_guarded apply all of them to the product.
name: exp-flat-floor-faults
description: "§7.2.1 flat floor with a camera dropout, packet loss and a gust"
duration_s: 20
seed: 724
world:
  shapes:
    - {kind: flat_ground, half_size_m: 100.0, seed: 721}
initial: {p_ned_m: [0.0, 0.0, -1.5], v_ned_m_s: [0.3, 0.0, 0.0]}
controller:
  law: known_normal
  apertures: [{direction: down, theta0_deg: 20}]
  v_star_m_s: 0.3
  d_star_m: 1.5
  k_p: 22.5
  k_d: 7.2
  k_v: 10.0
  k_vi: 5.0
  drag_1_s: 0.37
  rate_hz: 25
faults:
  - {kind: camera_dropout, start_s: 4.0, duration_s: 1.0}
  - {kind: packet_loss, start_s: 8.0, duration_s: 3.0, rate: 0.1}
  - {kind: wind_gust, start_s: 12.0, duration_s: 2.0, peak_ned_m_s: [2.0, 1.0, 0.0]}
