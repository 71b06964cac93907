"""The ground station: the fixed-rate formation loop, mission steps, control socket, flight log.

Modules: ``clock`` (station clock, scaled by the emulator's speedup; fixed-rate scheduler),
``loop`` (one tick: snapshot → controller → safety → send), ``fleet`` (MAVLink vehicles as loop
members, in the common frame), ``mission`` (connect / arm / takeoff / start / hold / land /
abort per autopilot), ``control_socket`` (JSON lines over a Unix socket), ``status`` (the
status table), ``flightlog`` (telemetry → trajectories for the report), ``commands`` (the one
command handler behind the control socket and MQTT; ``reshape``: the checks of a retarget or
reshape), ``state`` (the state stream), ``mqtt`` / ``mqtt_auth`` / ``mqtt_client`` /
``broker`` (the MQTT bridge, signed commands, an operator's client, a local mosquitto). See
docs/station.md and docs/mqtt.md.
"""
