"""Pairing colour and depth messages by stamp (in place of message_filters, not available as a
wheel), and the queue of one between the subscriptions and the segmentation thread."""
from __future__ import annotations

import threading
from collections import deque
from typing import Any, Optional, Tuple

__all__ = ["StampPairer", "LatestSlot"]


class StampPairer:
    """Pairs each colour message with the depth message nearest in stamp, within ``slop``.

    Each side keeps its last ``buffer`` messages unpaired; a pair consumes both messages and
    every older one on both sides (they can only pair with stale partners). A message dropped
    without a partner is counted in ``unpaired``; ``misses`` counts those since the last pair
    and ``nearest_miss_ns`` is the smallest stamp difference any of them had to a message of
    the other side (None when the other side sent none: ``miss_side`` is the side of the last
    one), which says why they do not pair.
    """

    def __init__(self, *, slop: float, buffer: int = 5):
        """
        Args:
            slop: largest stamp difference of a pair, seconds.
            buffer: unpaired messages kept per side.
        """
        if not slop >= 0:
            raise ValueError(f"slop must be >= 0 seconds, got {slop}")
        self.slop_ns = int(round(slop * 1e9))
        self.buffer = int(buffer)
        # per side: [stamp_ns, item, nearest stamp difference to the other side so far (None: none seen)]
        self._sides = {"color": deque(), "depth": deque()}
        self.unpaired = 0  # messages dropped without a partner
        self.misses = 0  # of those, since the last pair
        self.nearest_miss_ns: Optional[int] = None
        self.miss_side: Optional[str] = None

    def _drop(self, side: str, entry: list) -> None:
        self.unpaired += 1
        self.misses += 1
        self.miss_side = side
        if entry[2] is not None and (self.nearest_miss_ns is None or entry[2] < self.nearest_miss_ns):
            self.nearest_miss_ns = entry[2]

    def add(self, side: str, stamp_ns: int, item: Any) -> Optional[Tuple[Any, Any]]:
        """Add a message of ``side`` ("color" or "depth"); returns (colour item, depth item) when
        it completes a pair, else None."""
        other_side = "depth" if side == "color" else "color"
        mine, other = self._sides[side], self._sides[other_side]
        if len(mine) == self.buffer:
            self._drop(side, mine.popleft())
        entry = [stamp_ns, item, None]
        for e in other:
            gap = abs(e[0] - stamp_ns)
            e[2] = gap if e[2] is None else min(e[2], gap)
            entry[2] = gap if entry[2] is None else min(entry[2], gap)
        mine.append(entry)
        best = min(other, key=lambda e: abs(e[0] - stamp_ns), default=None)
        if best is None or abs(best[0] - stamp_ns) > self.slop_ns:
            return None
        for queue_side, queue, used in ((side, mine, entry), (other_side, other, best)):
            while queue and queue[0][0] <= used[0]:
                e = queue.popleft()
                if e is not used:
                    self._drop(queue_side, e)
        self.misses, self.nearest_miss_ns = 0, None
        return (item, best[1]) if side == "color" else (best[1], item)


class LatestSlot:
    """A queue of one: ``put`` replaces a waiting item (counted in ``dropped``), ``get`` waits
    for one. So a consumer is never more than one item behind the producer."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item: Any = None
        self._full = False
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """Store ``item``; True when it replaced one that was still waiting."""
        with self._cond:
            replaced = self._full
            self.dropped += int(replaced)
            self._item, self._full = item, True
            self._cond.notify()
            return replaced

    def get(self, timeout: Optional[float] = None) -> Optional[Any]:
        """The waiting item (taken out), waiting up to ``timeout`` seconds; None on timeout or
        after close()."""
        with self._cond:
            self._cond.wait_for(lambda: self._full or self._closed, timeout)
            if not self._full or self._closed:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def close(self) -> None:
        """Wake every get(), which returns None from now on."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
