"""Messages kept by plant step, for the lockstep loops.

A lockstep loop needs the message that belongs to a given step (the command of tick
``k - d``, the state of step ``k``); the transport delivers them in order, but the
loop may take a few at once. :class:`ByStep` holds them until asked. It is used by one
thread only (the loop's): the inputs are taken from Zenoh by the loop itself.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class ByStep(Generic[T]):
    """Items keyed by plant step; old ones are forgotten once ``keep`` newer ones exist."""

    def __init__(self, keep: int = 64) -> None:
        self._items: dict[int, tuple[T, int]] = {}
        self._keep = keep
        self.newest = -1
        self.duplicates = 0

    def put(self, step: int, item: T, recv_ns: int) -> None:
        """Store the item of ``step`` (a second item for the same step is counted)."""
        if step in self._items:
            self.duplicates += 1
        self._items[step] = (item, recv_ns)
        self.newest = max(self.newest, step)
        if len(self._items) > 2 * self._keep:
            for s in [s for s in self._items if s < self.newest - self._keep]:
                del self._items[s]

    def wait_for(self, step: int, fetch: Callable[[float], bool], until: float
                 ) -> tuple[T, int] | None:
        """The item of ``step``, calling ``fetch(until)`` -- which puts what arrives, or says
        False once it gave up (``until``, monotonic s, has passed, or a stop) -- till it is here."""
        while step not in self._items:
            if not fetch(until):
                return None
        return self._items[step]
