# The paper's scenario (seed-paper.txt, Tables 1-3), exactly.
# Five vehicles: the zero-offset "virtual leader" is a vehicle like the others, and every vehicle
# tracks the leader reference x_d + offset (ERRATA.md §3). Obstacles are points (radius 0).
# Topology: the leader reference linked to all, the vehicles in a ring (ERRATA.md §5).
# The urls/sysids are PX4 SITL's (instance i: udp 14540+i, sysid i+1) for the emulator demo.
name: paper-five

# PX4 SITL's default home; ENU (0, 0, 0) of the formation.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 489.0}

leader:
  start_m: [0, 0, 0]
  target_m: [19, 19, 19]

vehicles:
  - {name: leader, offset_m: [0, 0, 0], start_m: [0, 0, 0],
     url: "udpin://0.0.0.0:14540", sysid: 1, autopilot: px4}
  - {name: follower1, offset_m: [0.25, 0, 0.5], start_m: [0.25, 0, 0.5],
     url: "udpin://0.0.0.0:14541", sysid: 2, autopilot: px4}
  - {name: follower2, offset_m: [0.5, 0.5, 0], start_m: [0.5, 0.5, 0],
     url: "udpin://0.0.0.0:14542", sysid: 3, autopilot: px4}
  - {name: follower3, offset_m: [0.75, 0, 1], start_m: [0.75, 0, 1],
     url: "udpin://0.0.0.0:14543", sysid: 4, autopilot: px4}
  - {name: follower4, offset_m: [1, 1, 0], start_m: [1, 1, 0],
     url: "udpin://0.0.0.0:14544", sysid: 5, autopilot: px4}

topology:
  kind: ring
  leader_links: all

# Table 1. eta (the loop-closure trigger, m/s^2) and r_goal (improved near-target radius, m)
# are not in the paper: left out here so that the control law's documented choices apply
# (PAPER_GAINS, docs/control.md).
gains:
  alpha: 10
  gamma: 3
  a: 0.1
  b: 0.01
  alpha1: 1
  alpha2: 1
  alpha3: 10
  alpha4: 400
  alpha5: 50
  alpha6: 1
  d_tmin: 10
  d_bmin: 0.005
  d_safe: 0.05
  d_o: 2
  k1: 500
  k2: 10
  k3: 100
  k4: 1

# Table 3.
obstacles:
  - {center_m: [2, 2, 4], radius_m: 0}
  - {center_m: [4.5, 4.5, 2], radius_m: 0}
  - {center_m: [7, 7.5, 6], radius_m: 0}
  - {center_m: [10, 10, 11.5], radius_m: 0}
  - {center_m: [13, 13.5, 12.5], radius_m: 0}
  - {center_m: [17, 15, 17], radius_m: 0}

limits:
  accel_mps2: null
  speed_mps: null
  collision_distance_m: 0.2

control:
  variant: improved
  loop_period_s: null
  latency_s: 0.0
  sal_threshold: null
  seed: 0
  gain_profile: config
  setpoint_form: accel
  predict: true
  plant_lag_s: 0.0

station:
  sysid: 255
  compid: 190
  rate_hz: 50
  stale_after_s: 0.5
  connect_timeout_s: 30
