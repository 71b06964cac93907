"""The operator's ways in to a running station: one command handler and its Unix socket.

Owns the handler behind every operator command, whatever carries it (``commands``:
``Operator``; the control socket, MQTT, the agents) and the control socket's server and client
(``control_socket``: JSON lines over a Unix socket; docs/station.md). It may import
``station``, ``safety`` and ``errors``; ``mqtt``, ``agent`` and ``cli`` build on it.
"""
