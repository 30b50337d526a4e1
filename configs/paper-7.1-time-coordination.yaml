# Paper section 7.1: two drones on the circle of eq. 29, phase shift pi, vehicle 1 leader.
# The mission pace is known to the leader only and lowered 1 -> 0.9 at 23 s and -> 0.8 at 44 s;
# the follower recovers it through its integral term chi_I.
version: 1
name: paper-7.1-time-coordination
description: Two AR.Drone-like quadrotors, leader-follower time coordination (paper figures 2-4)
duration_s: 60
rate_hz: 50
record_hz: 25
seed: 1
d_safe_m: 0.4
gains: {a: 1.0, b: 1.5, k: 0.5}
bounds:
  gamma_dot_max: 0.25     # eq. 5
  gamma_ddot_max: 0.1     # eq. 6
  pace_dot_max: 0.2       # eq. 19
  pace_ddot_max: 0.1      # eq. 20
initial: {gamma_s: 0.0, gamma_dot: 1.0, chi_i: 1.0}
pace:
  schedule:
    - {t_s: 0, pace: 1.0}
    - {t_s: 23, pace: 0.9}
    - {t_s: 44, pace: 0.8}
vehicles:
  - id: drone1
    role: leader
    model: {type: second_order, max_speed_mps: 1.0, max_accel_mps2: 1.0}
    trajectory: {type: circle, center_m: [0, 0, 1.0], radius_m: 1.5, omega_radps: 0.15, phase_rad: 0.0}
  - id: drone2
    role: follower
    model: {type: second_order, max_speed_mps: 1.0, max_accel_mps2: 1.0}
    trajectory: {type: circle, center_m: [0, 0, 1.0], radius_m: 1.5, omega_radps: 0.15, phase_rad: 3.141592653589793}
network:
  topology: all_to_all
  freshness_s: 0.5
