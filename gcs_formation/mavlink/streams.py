"""What a vehicle's telemetry streams and liveness run on: a bounded queue that drops its
oldest item, and one HEARTBEAT-age timer per event loop for every open vehicle.

Apart from :mod:`gcs_formation.mavlink.vehicle` so that it can be read (and reused) without
the vehicle: the watch knows a vehicle only as :class:`Watched`.
"""

from __future__ import annotations

import asyncio
import logging
import weakref
from collections import deque
from typing import Any, Protocol

# The vehicle's logger: a failing liveness check reads as the vehicle's, as it always did.
log = logging.getLogger("gcs_formation.mavlink.vehicle")


class Watched(Protocol):
    """What :class:`LivenessWatch` needs of a vehicle (a ``Vehicle`` supplies it)."""

    name: str

    @property
    def liveness_period_s(self) -> float: ...
    def check_liveness(self) -> None: ...


class StreamQueue:
    """A bounded queue that drops its oldest item (counted) and can be failed."""

    def __init__(self, maxsize: int):
        self.items: deque[Any] = deque(maxlen=maxsize)
        self.dropped = 0
        self.error: BaseException | None = None
        self._waiter: asyncio.Future[None] | None = None

    def push(self, item: Any) -> None:
        if len(self.items) == self.items.maxlen:
            self.dropped += 1
        self.items.append(item)
        self._wake()

    def fail(self, exc: BaseException) -> None:
        self.error = exc
        self._wake()

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def get(self) -> Any:
        while not self.items:
            if self.error is not None:
                raise self.error
            self._waiter = asyncio.get_running_loop().create_future()
            await self._waiter
        return self.items.popleft()


class LivenessWatch:
    """Every open vehicle's HEARTBEAT age, checked by one task per event loop: hundreds of
    vehicles need one timer, not hundreds of tasks waking four times a second."""

    @classmethod
    def of_running_loop(cls) -> LivenessWatch:
        loop = asyncio.get_running_loop()
        watch = _WATCHES.get(loop)
        if watch is None:
            _WATCHES[loop] = watch = cls()
        return watch

    def __init__(self) -> None:
        self.vehicles: dict[Watched, None] = {}
        self._task: asyncio.Task[None] | None = None

    def add(self, v: Watched) -> None:
        self.vehicles[v] = None
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(),
                                                                name="vehicle liveness")

    def discard(self, v: Watched) -> None:
        self.vehicles.pop(v, None)
        if not self.vehicles and self._task is not None:
            self._task.cancel()
            self._task = None

    async def _run(self) -> None:
        while self.vehicles:
            await asyncio.sleep(min(v.liveness_period_s for v in self.vehicles))
            for v in list(self.vehicles):
                try:
                    v.check_liveness()
                except Exception:
                    log.exception("%s: liveness check failed", v.name)


_WATCHES: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, LivenessWatch] = \
    weakref.WeakKeyDictionary()
