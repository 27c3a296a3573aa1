"""Pair colour and aligned-depth frames by timestamp (message_filters' approximate sync, minimal)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class FramePair(Generic[T]):
    """A colour and a depth item whose stamps differ by at most the pairer's slop."""

    stamp_s: float  # the colour frame's stamp, s
    colour: T
    depth: T


class FramePairer(Generic[T]):
    """Keeps the last ``capacity`` unpaired colour and depth items and pairs them by nearest stamp.

    ``slop_s`` is the largest stamp difference accepted as one frame, s. When a pair forms, it and
    everything older in both queues are dropped, so each frame is paired at most once.
    """

    def __init__(self, slop_s: float = 0.025, capacity: int = 8) -> None:
        if not slop_s >= 0:
            raise ValueError(f"slop_s must be >= 0, got {slop_s!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.slop_s = float(slop_s)
        self._colour: deque[tuple[float, Any]] = deque(maxlen=capacity)
        self._depth: deque[tuple[float, Any]] = deque(maxlen=capacity)
        self.latest: FramePair[T] | None = None

    def add_colour(self, stamp_s: float, item: T) -> FramePair[T] | None:
        """Queue a colour item; returns the pair it completes, if any."""
        return self._add(self._colour, self._depth, stamp_s, item, colour_first=True)

    def add_depth(self, stamp_s: float, item: T) -> FramePair[T] | None:
        """Queue a depth item; returns the pair it completes, if any."""
        return self._add(self._depth, self._colour, stamp_s, item, colour_first=False)

    def _add(
        self,
        own: deque[tuple[float, Any]],
        other: deque[tuple[float, Any]],
        stamp_s: float,
        item: T,
        colour_first: bool,
    ) -> FramePair[T] | None:
        stamp_s = float(stamp_s)
        best = min(range(len(other)), key=lambda i: abs(other[i][0] - stamp_s), default=None)
        if best is None or abs(other[best][0] - stamp_s) > self.slop_s:
            own.append((stamp_s, item))
            return None
        other_stamp, other_item = other[best]
        for _ in range(best + 1):
            other.popleft()
        while own and own[0][0] <= stamp_s:
            own.popleft()
        pair = FramePair(stamp_s, item, other_item) if colour_first else FramePair(other_stamp, other_item, item)
        self.latest = pair
        return pair
