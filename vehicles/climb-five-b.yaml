# As vehicles/climb-five.yaml with smaller obstacles (1 m) closer to the path: real
# ArduCopter SITL ends it with a safety stop (left2 inside obstacle 0).
name: climb-five-b
leader:
  start_m: [9.08, 0, 0]
  target_m: [9.08, 40, 3]
vehicles:
  - {name: left2,  offset_m: [-2.4, -2, 0], start_m: [0, 0, 0], url: "udpin://0.0.0.0:14540", sysid: 1, autopilot: ardupilot}
  - {name: left1,  offset_m: [-1.2, -1, 0], start_m: [4.54, 0, 0], url: "udpin://0.0.0.0:14541", sysid: 2, autopilot: ardupilot}
  - {name: leader, offset_m: [0, 0, 0], start_m: [9.08, 0, 0], url: "udpin://0.0.0.0:14542", sysid: 3, autopilot: ardupilot}
  - {name: right1, offset_m: [1.2, -1, 0], start_m: [13.62, 0, 0], url: "udpin://0.0.0.0:14543", sysid: 4, autopilot: ardupilot}
  - {name: right2, offset_m: [2.4, -2, 0], start_m: [18.16, 0, 0], url: "udpin://0.0.0.0:14544", sysid: 5, autopilot: ardupilot}
topology: {kind: ring, leader_links: all}
gains: {d_o: 1.0, d_safe: 0.9}
obstacles:
  - {center_m: [8.0, 15, 1.0], radius_m: 1.0}
  - {center_m: [10.5, 28, 2.2], radius_m: 1.0}
limits: {accel_mps2: 3.0, speed_mps: 5.0, collision_distance_m: 0.5}
control: {variant: improved, gain_profile: flight, loop_period_s: 0.02, latency_s: 0.02, plant_lag_s: 0.05}
station: {rate_hz: 50, stale_after_s: 0.5, connect_timeout_s: 90}
