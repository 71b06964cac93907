"""``--truth FILE``: every vehicle's true state over time, CSV or NPZ (by extension).

Columns (one row per vehicle per sample): t_s (sim), sysid, n_m, e_m, d_m, vn_mps, ve_mps,
vd_mps, an_mps2, ae_mps2, ad_mps2, armed (0/1), custom_mode. NED around the vehicle's own home
(its EKF origin; HOME_POSITION / GPS_GLOBAL_ORIGIN give the geodetic point). CSV rows are
written as they are taken (flushed each second of wall time); NPZ is written at exit, with one
array per column plus ``home_lat_deg``/``home_lon_deg``/``home_alt_m`` per sysid.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.errors import EndpointError

COLUMNS = ["t_s", "sysid", "n_m", "e_m", "d_m", "vn_mps", "ve_mps", "vd_mps", "an_mps2",
           "ae_mps2", "ad_mps2", "armed", "custom_mode"]


class TruthRecorder:
    """Samples vehicles at ``rate_hz`` sim time and writes them to ``path``."""

    def __init__(self, path: str | Path, rate_hz: float = 50.0) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.path.suffix.lower() == ".npz":
                self.path.touch()
        except OSError as exc:
            raise EndpointError(f"--truth {path}: cannot write: {exc.strerror}") from exc
        self.kind = "npz" if self.path.suffix.lower() == ".npz" else "csv"
        self.interval_s = 1.0 / rate_hz
        self._next_s = 0.0
        self._rows: list[list[float]] = []
        self._homes: dict[int, tuple[float, float, float]] = {}
        self._fh = None
        self._last_flush = time.monotonic()
        if self.kind == "csv":
            try:
                self._fh = self.path.open("w", encoding="utf-8")
            except OSError as exc:
                raise EndpointError(f"--truth {path}: cannot write: {exc.strerror}") from exc
            self._fh.write(",".join(COLUMNS) + "\n")

    def sample(self, now_s: float, vehicles: list[Any]) -> None:
        if now_s + 1e-9 < self._next_s:
            return
        self._next_s = now_s + self.interval_s
        for v in vehicles:
            pos, vel, acc, armed, mode = v.truth_row()
            row = [now_s, v.sysid, *pos, *vel, *acc, int(armed), mode]
            self._homes.setdefault(v.sysid, (v.home.lat_deg, v.home.lon_deg, v.home.alt_m))
            if self._fh is not None:
                self._fh.write(f"{now_s:.4f},{v.sysid}," + ",".join(f"{x:.5f}" for x in row[2:11])
                               + f",{int(armed)},{mode}\n")
            else:
                self._rows.append(row)
        if self._fh is not None and time.monotonic() - self._last_flush > 1.0:
            self._fh.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
            return
        arr = np.array(self._rows, dtype=float).reshape(-1, len(COLUMNS))
        data = {c: arr[:, i] for i, c in enumerate(COLUMNS)}
        ids = sorted(self._homes)
        data["home_sysid"] = np.array(ids, dtype=float)
        data["home_lat_deg"] = np.array([self._homes[i][0] for i in ids])
        data["home_lon_deg"] = np.array([self._homes[i][1] for i in ids])
        data["home_alt_m"] = np.array([self._homes[i][2] for i in ids])
        np.savez(self.path, **data)
