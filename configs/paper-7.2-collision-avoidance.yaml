# Paper section 7.2: three ground robots on a 1.5 m circle (followers) and a hovering drone
# as the (virtual) leader. A non-cooperative obstacle crosses robot 1's path; at about 15 s it
# slows down and, without avoidance, robot 1 would come closer than d_safe = 0.4 m (the light-
# blue line of figure 7). Only the leader (the ground station) senses the obstacle; it lowers
# the mission pace (case 2, gamma_safe = -2 s) and the followers recover it through chi_I.
#
# Geometry: robots at 0.15 rad/s (0.225 m/s); the obstacle at 0.45 m/s crosses robot 1's path at
# gamma_* = 40 s, nominally 3.5 s ahead of it (nominal gamma_delta = -3.5 s). With these speeds
# the region within d_safe spans gamma_delta > -1.7 s, so the paper's gamma_safe = -2 s is safe.
version: 1
name: paper-7.2-collision-avoidance
description: Three Turtlebot3-like robots, a hovering virtual leader and a slowing obstacle (paper figures 6-9)
duration_s: 80
rate_hz: 50
record_hz: 10
seed: 2
d_safe_m: 0.4
gains: {a: 1.0, b: 1.5, k: 0.5}
bounds:
  gamma_dot_max: 0.2      # eq. 5
  gamma_ddot_max: 0.1     # eq. 6
  pace_dot_max: 0.2       # eq. 19
  pace_ddot_max: 0.1      # eq. 20
vehicles:
  - id: leader
    role: leader
    virtual: true         # the hovering drone / ground station: coordinates, never near the robots
    trajectory: {type: hover, position_m: [0, 0, 1.5]}
  - id: robot1
    role: follower
    model: {type: unicycle, max_speed_mps: 0.3, max_accel_mps2: 0.5, max_yaw_rate_radps: 2.84}
    mavlink: {model: ground, sysid: 2}   # the same unicycle as a MAVLink rover in networked runs
    trajectory: {type: circle, center_m: [0, 0, 0], radius_m: 1.5, omega_radps: 0.15, phase_rad: 0.0}
  - id: robot2
    role: follower
    model: {type: unicycle, max_speed_mps: 0.3, max_accel_mps2: 0.5, max_yaw_rate_radps: 2.84}
    mavlink: {model: ground, sysid: 3}
    trajectory: {type: circle, center_m: [0, 0, 0], radius_m: 1.5, omega_radps: 0.15, phase_rad: 2.0943951023931953}
  - id: robot3
    role: follower
    model: {type: unicycle, max_speed_mps: 0.3, max_accel_mps2: 0.5, max_yaw_rate_radps: 2.84}
    mavlink: {model: ground, sysid: 4}
    trajectory: {type: circle, center_m: [0, 0, 0], radius_m: 1.5, omega_radps: 0.15, phase_rad: 4.1887902047863905}
network:
  topology: all_to_all
  freshness_s: 0.5
obstacle:
  id: intruder
  trajectory: {type: line, start_m: [-14.982, -0.695, 0.0], velocity_mps: [0.4499, 0.0076, 0.0]}
  pace_profile:
    - {t_s: 0, pace: 1.0}
    - {t_s: 15, pace: 0.85}
    - {t_s: 50, pace: 1.0}
  pace_ddot_max: 0.1
  pace_dev_max: 0.2
avoidance:
  enabled: true
  switch_off_s: 65
  case: auto              # robots 2 and 3: case and gamma_safe derived from the geometry
  gamma_safe_s: auto
  epsilon_s: 0.3
  eta: 0.1
  protect: [robot1, robot2, robot3]
  vehicles:
    robot1: {case: 2, gamma_safe_s: -2.0}   # the paper's value for the threatened robot
