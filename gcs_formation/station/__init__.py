"""The station proper: one process flying the formation through its vehicles' MAVLink links.

Owns ``Station`` (``core``: links, vehicles, the common frame, the loop task, events), the
connection steps (``connect``), the fleet members as the loop sees them (``fleet``), the
fixed-rate formation loop (``loop``: snapshot → controller → safety → send), the mission steps
(``mission``: arm / takeoff / start / stop / ``fly``) and the end of a flight with its landing
footprint (``landing``: land / rtl / abort / Ctrl-C), the station clock (``clock``), the flight
file as flown (``settings``, with the signing keys), the state stream every watcher reads
(``state``) and the status table (``status``). It may import ``config``, ``control``,
``safety``, ``mavlink``, ``frames``, ``flightlog`` and ``errors``; never ``mqtt``,
``operator``, ``agent``, ``live`` or ``cli``, which build on it. See docs/station.md.
"""
