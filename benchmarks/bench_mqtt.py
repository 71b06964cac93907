"""What the MQTT bridge costs the station, and how fast it answers.

For each fleet size, the station's real formation loop (as ``bench_station.py``: sim-bridge,
ideal model, PX4 style, the reference held, every vehicle streamed at 50 Hz) runs for
``--seconds`` three times: without the bridge, and with it publishing the state stream at
5 Hz and at 20 Hz to a local mosquitto (``station/broker.py``), a dashboard (paho) subscribed
to everything and an operator sending signed ``status`` commands from another thread (one
at a time, 0.1 s apart). Printed per run:

- ``tick mean`` / ``tick p99`` / ``rate`` / ``overruns``: the formation loop (wall);
- ``state/vehicle``: state messages per vehicle per second received by the dashboard, and
  the rate computed from their own ``t_s`` stamps (what the MQTT test checks);
- ``status rtt``: signed command → ack round trip, median / p95 (connect, publish, verify,
  execute, ack; each command opens its own connection, as ``gcs-formation status --mqtt``).

Usage: ``python3 benchmarks/bench_mqtt.py [--sizes 5,25] [--seconds 10] [--rates 5,20]``.
Numbers depend on the machine and its load; emulator, broker and station share the cores.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import io
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import paho.mqtt.client as paho
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_station import HOME, fleet_yaml  # noqa: E402

from gcs_formation.config import MqttConfig, load_config  # noqa: E402
from gcs_formation.emulator import EmulatorProcess, fleet_for, free_udp_ports  # noqa: E402
from gcs_formation.mqtt.auth import read_key_file, write_key_file  # noqa: E402
from gcs_formation.mqtt.bridge import MqttBridge  # noqa: E402
from gcs_formation.mqtt.broker import LocalBroker  # noqa: E402
from gcs_formation.mqtt.client import send_command  # noqa: E402
from gcs_formation.operator.commands import Operator  # noqa: E402
from gcs_formation.station.clock import StationClock  # noqa: E402
from gcs_formation.station.core import Station  # noqa: E402


class Counter:
    """A dashboard counting state messages and keeping their ``t_s`` per vehicle."""

    def __init__(self, port: int, password: str, root: str):
        self.t: dict[str, list[float]] = {}
        self.lock = threading.Lock()
        self.counting = False
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
        c.username_pw_set("dashboard", password)
        c.on_message = self._msg
        c.connect("127.0.0.1", port)
        c.subscribe(f"{root}/state/+")
        c.loop_start()
        self.c = c

    def _msg(self, client: object, userdata: object, msg: paho.MQTTMessage) -> None:
        if not self.counting:
            return
        d = json.loads(msg.payload)
        with self.lock:
            self.t.setdefault(d["vehicle"], []).append(d["t_s"])

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


async def measure(cfg, seconds: float, broker: LocalBroker | None, key: bytes | None) -> dict:
    quiet = io.StringIO()
    out: dict = {}
    async with Station(cfg, clock=StationClock(), live_table=False, out=quiet) as st:
        loop = st.loop
        assert loop is not None
        loop.streaming[:] = True
        bridge: contextlib.AbstractAsyncContextManager = contextlib.nullcontext()
        if cfg.station.mqtt is not None:
            bridge = MqttBridge(st, cfg.station.mqtt, Operator(st))
        async with bridge:
            counter = None
            root = f"gcs-formation/{cfg.name}"
            if broker is not None:
                counter = Counter(broker.port, broker.password("dashboard"), root)
                await asyncio.sleep(1.0)   # connected, subscribed
            st.start_loop()
            if counter is not None:
                counter.counting = True
            t_end = time.monotonic() + seconds
            rtts: list[float] = []
            if broker is not None and key is not None:
                def one() -> float:
                    t0 = time.perf_counter()
                    ack = asyncio.run(send_command(
                        "127.0.0.1", broker.port, username="operator",
                        password=broker.password("operator"), operator="operator", key=key,
                        topic_root=root, cmd="status", timeout_s=10))
                    assert ack.get("ok"), ack
                    return time.perf_counter() - t0
                while time.monotonic() < t_end:
                    rtts.append(await asyncio.to_thread(one))
                    await asyncio.sleep(0.1)   # an operator at 10 commands/s at most
            await asyncio.sleep(max(0.0, t_end - time.monotonic()))
            out.update(loop.stats())
            if counter is not None:
                counter.counting = False
                counter.close()
                with counter.lock:
                    per = [len(v) / seconds for v in counter.t.values()]
                    stamp = [(len(v) - 1) / (v[-1] - v[0]) for v in counter.t.values()
                             if len(v) > 1]
                out["state_msgs_per_s"] = float(np.mean(per)) if per else 0.0
                out["state_rate_stamp_hz"] = (float(min(stamp)), float(max(stamp))) if stamp \
                    else (0.0, 0.0)
                out["heard"] = len(counter.t)
            out["rtt"] = rtts
        await st.stop_loop()
    return out


def run(n: int, seconds: float, rate_hz: float | None) -> dict:
    ports = free_udp_ports(n)
    with tempfile.TemporaryDirectory(prefix="bench-mqtt-") as tmp:
        raw = fleet_yaml(n, ports)
        path = Path(tmp) / "fleet.yaml"
        path.write_text(yaml.safe_dump(raw))
        cfg = load_config(path)
        fleet = fleet_for(list(cfg.names), cfg.starts_m, autopilot="px4", home=HOME,
                          udp_ports=ports, model="ideal", extra={"ready_after_s": 0.5})
        with contextlib.ExitStack() as stack:
            broker = key = None
            if rate_hz is not None:
                broker = stack.enter_context(LocalBroker(Path(tmp) / "broker", verbose=False))
                write_key_file(Path(tmp) / "operator.key")
                key = read_key_file(Path(tmp) / "operator.key", "operator")
                mq = MqttConfig(url=broker.url, host="127.0.0.1", port=broker.port,
                                username="station",
                                password_file=broker.password_file("station"), rate_hz=rate_hz,
                                operators=(("operator", Path(tmp) / "operator.key"),))
                cfg = dataclasses.replace(cfg, station=dataclasses.replace(cfg.station, mqtt=mq))
            stack.enter_context(EmulatorProcess(fleet, workdir=Path(tmp), ready_timeout_s=120))
            return asyncio.run(measure(cfg, seconds, broker, key))


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--sizes", default="5,25")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rates", default="5,20")
    args = ap.parse_args()
    rates: list[float | None] = [None] + [float(r) for r in args.rates.split(",")]
    print(f"{'vehicles':>8} {'bridge':>8} {'tick mean':>10} {'tick p99':>9} {'rate':>8} "
          f"{'overruns':>8} {'state/vehicle (recv, stamps)':>29} {'status rtt med / p95':>21}")
    for n in [int(x) for x in args.sizes.split(",")]:
        for r in rates:
            s = run(n, args.seconds, r)
            bridge = "off" if r is None else f"{r:g} Hz"
            state = "-"
            rtt = "-"
            if r is not None:
                lo, hi = s["state_rate_stamp_hz"]
                state = (f"{s['state_msgs_per_s']:.2f}/s, {lo:.2f}-{hi:.2f} Hz "
                         f"({s['heard']}/{n})")
                if s["rtt"]:
                    a = 1e3 * np.asarray(s["rtt"])
                    rtt = f"{np.median(a):.1f} / {np.percentile(a, 95):.1f} ms ({len(a)})"
            print(f"{n:>8} {bridge:>8} {1e3 * s['tick_time_mean_s']:>7.2f} ms "
                  f"{1e3 * s['tick_time_p99_s']:>6.2f} ms {s['achieved_rate_hz']:>5.1f} Hz "
                  f"{s['overruns']:>8} {state:>29} {rtt:>21}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
