# The chevron (vehicles/chevron.yaml) on a 72 m leg at the speed limit (issue 22): five quads
# 5.4 m between neighbours, two spherical obstacles on the path, speed_mps 5. The leader
# reference's damping (alpha5 5 /s) would cruise far faster than 5 m/s, so the commands sit on
# the speed limit for most of the leg: what the vehicles' true speed must stay within. The
# acceleration cap is the demo's 5 m/s² (with PX4's 1 /s drag a 3 m/s² cap tops out at 3 m/s).
#
# Starts match the SITL kit's homes: ArduCopter instance i is ~4.54 m east of instance 0
# (0.00005° of longitude at CMAC); PX4 SIH instances with PX4_HOME_SPACING_M=4.54. The urls
# are PX4 SITL's (instance i: udp 14540+i, sysid i+1); benchmarks/sitl_flight.py and
# `gcs-formation demo --scenario` rewrite them for the autopilot they fly.
name: chevron-long

leader:
  start_m: [9.08, 0, 0]
  target_m: [9.08, 72, 0]

vehicles:
  - {name: left2,  offset_m: [-9, -6, 0],  start_m: [0, 0, 0],
     url: "udpin://0.0.0.0:14540", sysid: 1, autopilot: px4}
  - {name: left1,  offset_m: [-4.5, -3, 0], start_m: [4.54, 0, 0],
     url: "udpin://0.0.0.0:14541", sysid: 2, autopilot: px4}
  - {name: leader, offset_m: [0, 0, 0],    start_m: [9.08, 0, 0],
     url: "udpin://0.0.0.0:14542", sysid: 3, autopilot: px4}
  - {name: right1, offset_m: [4.5, -3, 0],  start_m: [13.62, 0, 0],
     url: "udpin://0.0.0.0:14543", sysid: 4, autopilot: px4}
  - {name: right2, offset_m: [9, -6, 0],   start_m: [18.16, 0, 0],
     url: "udpin://0.0.0.0:14544", sysid: 5, autopilot: px4}

topology:
  kind: ring
  leader_links: all

# The paper's Table 1 except the ranges, which scale with the vehicles: obstacles repel from
# 2 m off their surface (d_o), vehicles from 2.5 m apart (d_safe, above collision_distance_m).
gains:
  d_o: 2.0
  d_safe: 2.5
  alpha5: 5.0

obstacles:
  - {center_m: [6, 30, 0], radius_m: 2.5}
  - {center_m: [14, 52, 0], radius_m: 2.0}

limits:
  accel_mps2: 5.0
  speed_mps: 5.0
  collision_distance_m: 1.0

control:
  variant: improved
  gain_profile: flight
  loop_period_s: 0.02
  latency_s: 0.02
  plant_lag_s: 0.05

station:
  rate_hz: 50
  stale_after_s: 0.5
  connect_timeout_s: 90
