"""Robot–obstacle contacts in the MuJoCo scene, counted as episodes with where and when."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from sim.scene import ROBOT_CLEARANCE_BODIES, SceneSpec

# --------------------------------------------------------------------------- contacts


@dataclass
class ContactEvent:
    """The start of a collision episode, and what the controller knew of that obstacle then.

    ``outcome`` is perception's outcome for the obstacle's marker in the cycle before the
    contact (``lost``: not in the image; ``missing_depth``: seen without valid depth, as
    inside the sensor's minimum range), ``h`` its h_i in that cycle (None: no h was
    computed, the filter had nothing to act on), ``last_h_age_s`` how long before the
    contact it last had an h_i [s] (None: never in this run).
    """

    t_s: float
    obstacle: str
    outcome: str = ""
    h: float | None = None
    last_h_age_s: float | None = None


class ContactCounter:
    """Counts collisions: contact episodes between the robot's end (gripper, camera, flange) and obstacles.

    Called after every physics step. An episode starts when some robot–obstacle geom pair
    touches after at least ``gap_steps`` physics steps without any such contact (so the
    chatter of one impact counts once); ``events`` holds one :class:`ContactEvent` per episode.
    """

    def __init__(self, model: mujoco.MjModel, spec: SceneSpec, gap_steps: int = 50):
        def geoms(body: str) -> set[int]:
            b = model.body(body).id
            return {g for g in range(model.ngeom) if model.geom_bodyid[g] == b}

        robot = set().union(*(geoms(b) for b in ROBOT_CLEARANCE_BODIES))
        self._obstacle_of = {g: o.name for o in spec.obstacles for g in geoms(o.name)}
        obstacles = set(self._obstacle_of)
        # partners[g]: the geoms that make a robot–obstacle pair with geom g (either order);
        # plain sets and lists: a physics step has a handful of contacts, numpy's per-call
        # cost would exceed the lookups
        self._partners: list[set[int]] = [set() for _ in range(model.ngeom)]
        for r in robot:
            self._partners[r] |= obstacles
        for o in obstacles:
            self._partners[o] |= robot
        self.gap_steps = gap_steps
        self.episodes = 0
        self.steps_in_contact = 0
        self.events: list[ContactEvent] = []
        self._free_steps = gap_steps

    def __call__(self, data: mujoco.MjData) -> None:
        """Update from the contacts of the last physics step."""
        n = data.ncon
        touching: tuple[int, int] | None = None
        if n:
            partners = self._partners
            touching = next(((a, b) for a, b in data.contact.geom[:n].tolist() if b in partners[a]), None)
        if touching is not None:
            self.steps_in_contact += 1
            if self._free_steps >= self.gap_steps:
                self.episodes += 1
                a, b = touching
                name = self._obstacle_of.get(a) or self._obstacle_of[b]
                self.events.append(ContactEvent(float(data.time), name))
            self._free_steps = 0
        else:
            self._free_steps += 1
