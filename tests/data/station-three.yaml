# A short three-vehicle formation flight for the station's integration tests (a reduced
# version of the paper scenario: one obstacle, a 4 m leg, faster leader damping so that the
# flight lasts ~15 simulated seconds). The tests replace each url with free ports.
name: station-three
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
leader:
  start_m: [0, 0, 0]
  target_m: [3, 3, 1]
vehicles:
  - {name: a, offset_m: [0, 0, 0], start_m: [0, 0, 0], url: "udpin://127.0.0.1:0", sysid: 1, autopilot: px4}
  - {name: b, offset_m: [1.5, 0, 0.5], start_m: [1.5, 0, 0.5], url: "udpin://127.0.0.1:0", sysid: 2, autopilot: px4}
  - {name: c, offset_m: [0, 1.5, 0], start_m: [0, 1.5, 0], url: "udpin://127.0.0.1:0", sysid: 3, autopilot: px4}
topology: {kind: ring, leader_links: all}
gains:
  alpha: 10
  gamma: 3
  a: 0.1
  b: 0.01
  alpha1: 1
  alpha2: 1
  alpha3: 10
  alpha4: 400
  alpha5: 8
  alpha6: 1
  d_tmin: 10
  d_bmin: 0.005
  d_safe: 0.05
  d_o: 2
  k1: 500
  k2: 10
  k3: 100
  k4: 1
  eta: 1.0
  r_goal: 0.5
obstacles:
  - {center_m: [2.5, 0.5, 3.5], radius_m: 0}
limits: {accel_mps2: 5.0, speed_mps: 3.0, collision_distance_m: 0.2}
control:
  variant: improved
  loop_period_s: null
  latency_s: 0.02
  seed: 0
  gain_profile: flight
  setpoint_form: vel_accel
  predict: true
  plant_lag_s: 0.05
station: {sysid: 255, compid: 190, rate_hz: 50, stale_after_s: 0.5, connect_timeout_s: 30}
