"""The distributed mode: one agent per vehicle, each flying its own vehicle (docs/distributed.md).

Owns the agent's station (``station``: ``AgentStation``, one vehicle's station with the
neighbours as remote members heard over MQTT, and ``AgentOperator``), its pure control
(``control``: the follower's reference and the neighbours' models) and its bridge and process
(``bridge``: ``AgentBridge``, ``run_agent``). It may import ``station``, ``operator``, ``mqtt``,
``safety``, ``control``, ``mavlink``, ``flightlog``, ``config`` and ``errors``; only ``cli``
imports it.
"""
