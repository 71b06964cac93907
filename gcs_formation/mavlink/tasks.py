"""A small owner of named background tasks, cancelled and awaited together.

Links and vehicles are async context managers whose background work (readers, heartbeat,
liveness) must end when the context ends. ``asyncio.TaskGroup`` would cancel the *caller's*
task when a background task fails; here a failing task is logged and reported to ``on_error``
instead, so a broken reader becomes a ``LinkError`` on the vehicle's iterators, not a surprise
cancellation of the operator's code.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from typing import Any

log = logging.getLogger(__name__)


class TaskSet:
    """Named tasks started with :meth:`start` and ended with :meth:`aclose`."""

    def __init__(self, owner: str, on_error: Callable[[BaseException], None] | None = None):
        self._owner = owner
        self._on_error = on_error
        self._tasks: set[asyncio.Task[Any]] = set()

    def start(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        """Run ``coro`` as a task named ``OWNER:NAME``."""
        task = asyncio.get_running_loop().create_task(coro, name=f"{self._owner}:{name}")
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            log.error("task %s failed: %r", task.get_name(), exc, exc_info=exc)
            if self._on_error is not None:
                self._on_error(exc)

    async def aclose(self) -> None:
        """Cancel every task and wait until all have ended."""
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
