"""Fitted response-model parameters (JSON, written by ``python -m sim_bridge.fit``)."""
