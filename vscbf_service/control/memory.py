"""Obstacle memory: a base-frame box per sighted obstacle, kept when it leaves the view.

Each sighting of an obstacle gives a box in the robot's ``base`` frame that holds its
tracked point for every camera in Assumption 1's box
(:func:`~vscbf_service.control.camera_model.sighting_point_box`, the box its θ box is
built from), and a radius [m] that bounds how far its body extends from that point. The
memory keeps, per obstacle, the intersection of its sightings' boxes: each is sound
while the obstacle stays put, so their intersection is too, and it narrows as the
camera sees the obstacle from new poses. The box stays when the obstacle leaves the view.

The world is assumed static. A sighting whose box does not meet the remembered one
(an empty intersection) cannot come from the same fixed point: the obstacle moved. The
new box replaces the old and a ``moved`` event says so. A moved obstacle whose boxes
still overlap is not detected (its box then only narrows towards the overlap): that is
what the static-world assumption costs.

Remembered obstacles are kept until :meth:`ObstacleMemory.clear` (the task's end or an
operator's command). :meth:`ObstacleMemory.obstacles` gives them as coal obstacles, each
box inflated by its radius, for the h_geo rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np

from vscbf_service.control.distances import Obstacle
from vscbf_service.errors import MeasurementError

EventKind = Literal["remembered", "moved", "cleared"]


class RememberedObstacle(NamedTuple):
    """One obstacle as remembered: its box [lo, hi] in ``base`` [m] and its radius [m].

    ``sightings``: how many sightings the box is the intersection of (since the last
    replacement); ``last_seen_s``: the time of the last one [s].
    """

    name: str
    lo: np.ndarray
    hi: np.ndarray
    radius_m: float
    sightings: int
    last_seen_s: float

    @property
    def width_m(self) -> np.ndarray:
        """The box's sides [m]."""
        return self.hi - self.lo


class MemoryEvent(NamedTuple):
    """Something the memory did that an operator should hear of, with the time [s]."""

    kind: EventKind
    name: str
    t_s: float
    message: str


class ObstacleMemory:
    """The remembered obstacles, by name."""

    def __init__(self) -> None:
        self._boxes: dict[str, RememberedObstacle] = {}

    def __len__(self) -> int:
        return len(self._boxes)

    def __contains__(self, name: object) -> bool:
        return name in self._boxes

    def get(self, name: str) -> RememberedObstacle | None:
        """The remembered obstacle ``name``, or None."""
        return self._boxes.get(name)

    @property
    def remembered(self) -> tuple[RememberedObstacle, ...]:
        """Every remembered obstacle, in the order first sighted."""
        return tuple(self._boxes.values())

    def sight(
        self, name: str, box_m: Sequence[Sequence[float]] | np.ndarray, radius_m: float, t_s: float
    ) -> MemoryEvent | None:
        """Record a sighting: ``box_m`` is three [lo, hi] intervals in ``base`` [m].

        Returns the event of a first sighting (``remembered``) or of a replacement
        (``moved``); None when the box only narrowed. A malformed sighting raises
        :class:`MeasurementError` and changes nothing.
        """
        box = np.asarray(box_m, dtype=float)
        if box.shape != (3, 2) or not np.isfinite(box).all() or (box[:, 0] > box[:, 1]).any():
            raise MeasurementError(
                f"a sighting box must be 3 finite [lo, hi] intervals, got {box_m}", what=name
            )
        if not (np.isfinite(radius_m) and radius_m >= 0):
            raise MeasurementError(f"an obstacle radius must be finite and >= 0, got {radius_m}", what=name)
        lo, hi = box[:, 0].copy(), box[:, 1].copy()
        old = self._boxes.get(name)
        if old is None:
            self._boxes[name] = RememberedObstacle(name, lo, hi, float(radius_m), 1, t_s)
            return MemoryEvent("remembered", name, t_s, f"{name} remembered: box {_fmt(lo, hi)}")
        new_lo, new_hi = np.maximum(old.lo, lo), np.minimum(old.hi, hi)
        if (new_lo > new_hi).any():
            self._boxes[name] = RememberedObstacle(name, lo, hi, float(radius_m), 1, t_s)
            axes = ", ".join("xyz"[i] for i in np.flatnonzero(new_lo > new_hi))
            return MemoryEvent(
                "moved", name, t_s,
                f"{name} moved: sighted at {_fmt(lo, hi)}, outside its remembered box {_fmt(old.lo, old.hi)}"
                f" (disjoint in {axes}); the box is replaced",
            )
        # the radius bounds the body about the point: the smaller bound of two sound ones holds
        self._boxes[name] = RememberedObstacle(
            name, new_lo, new_hi, min(old.radius_m, float(radius_m)), old.sightings + 1, t_s
        )
        return None

    def clear(self, t_s: float, name: str | None = None) -> list[MemoryEvent]:
        """Forget one obstacle (``name``) or all of them; an event per obstacle forgotten."""
        names = list(self._boxes) if name is None else [name] if name in self._boxes else []
        for n in names:
            del self._boxes[n]
        return [MemoryEvent("cleared", n, t_s, f"{n} forgotten") for n in names]

    def obstacles(self, exclude: Sequence[str] = ()) -> tuple[Obstacle, ...]:
        """The remembered boxes, inflated by their radii, as obstacles (``exclude``: names left out)."""
        return tuple(
            Obstacle.from_box(r.name, r.lo, r.hi, inflate_m=r.radius_m)
            for r in self._boxes.values() if r.name not in exclude
        )


def _fmt(lo: np.ndarray, hi: np.ndarray) -> str:
    return "[" + ", ".join(f"{a:.3f}..{b:.3f}" for a, b in zip(lo, hi, strict=True)) + "] m"
