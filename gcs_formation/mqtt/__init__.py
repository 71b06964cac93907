"""MQTT: the station's state stream out and signed operator commands in (docs/mqtt.md).

Owns the bridge a station runs (``bridge``: ``MqttBridge``, TLS, topics), the command
signatures and the broker credentials (``auth``), an operator's one-shot client (``client``)
and its client for every agent of a distributed flight (``fleet_operator``), the local
mosquitto runner (``broker``), the delay relay (``delay_proxy``, run as ``python3 -m
gcs_formation.mqtt.delay_proxy``) and the payloads' JSON schemas (``schema.json``, package
data). It may import ``station``, ``config`` and ``errors`` (and aiomqtt); never ``operator``
(the bridge is handed its command handler), ``agent``, ``live`` or ``cli``.
"""
