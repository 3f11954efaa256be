"""The station's jobs and the fan-out of its messages: one job at a time (teach, plan, dry
run, replay), each with an id, a state and a result; :class:`EventHub` hands every
progress message to the WebSocket subscribers, from whatever thread it comes."""

from __future__ import annotations

import dataclasses
import threading
import time

from ..errors import PbdError


class Busy(PbdError):
    """Another job is running."""


class EventHub:
    """Fan-out of JSON-able messages from any thread to asyncio subscribers (WebSockets)."""

    def __init__(self):
        self._subs: list[tuple[object, object]] = []      # (loop, asyncio.Queue)
        self._lock = threading.Lock()

    def subscribe(self, loop, queue) -> None:
        with self._lock:
            self._subs.append((loop, queue))

    def unsubscribe(self, queue) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[1] is not queue]

    def publish(self, msg: dict) -> None:
        with self._lock:
            subs = list(self._subs)
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(_put_drop_oldest, q, msg)
            except RuntimeError:        # loop closed
                self.unsubscribe(q)


def _put_drop_oldest(q, msg) -> None:
    import asyncio
    try:
        q.put_nowait(msg)
    except asyncio.QueueFull:
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
        q.put_nowait(msg)


@dataclasses.dataclass
class Job:
    id: int
    kind: str
    state: str = "running"          # running | done | failed | stopped
    result: dict = dataclasses.field(default_factory=dict)
    error: str = ""
    started_unix_s: float = dataclasses.field(default_factory=time.time)
    ended_unix_s: float | None = None
    done: threading.Event = dataclasses.field(default_factory=threading.Event)

    def view(self) -> dict:
        return {"id": self.id, "kind": self.kind, "state": self.state, "result": self.result, "error": self.error,
                "started_unix_s": self.started_unix_s, "ended_unix_s": self.ended_unix_s}
