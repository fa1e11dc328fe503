"""sponge_swap: three plates in a row, two sponges on two of them; swap them through the empty plate.

Progress is counted in thirds, one per correct move (A to the empty plate, B to A's plate, A to
B's plate — or the same starting with B). A stage counts once the sponge rests on its plate
(inside the rim, on the plate, not held).
"""

from __future__ import annotations

from itertools import permutations
from typing import Any

import mujoco
import numpy as np

from ..experts import WaypointExpert, grasp_yaw, pick_and_place
from ..objects import COLOURS, free_box, plate
from ..physics import Physics
from .base import Expert, Task, register
from .blocks import body_pos, body_yaw

PLATE_RADIUS = 0.09
PLATE_EDGE_X = 0.22
"""The near edge of the plates is 22 cm from the robot base."""
PLATE_Y = (0.22, 0.0, -0.22)
"""Left, middle, right plate centres (y, m)."""
SPONGE = (0.045, 0.03, 0.0175)
SPONGES = ("sponge_blue", "sponge_orange")
ARRANGEMENTS = list(permutations(range(3), 2))
"""(plate of the blue sponge, plate of the orange sponge): the six start states."""
NEAR = 0.03
"""The simulated user lets the policy act once the tool is this close (horizontally) to its goal (m)."""


@register
class SpongeSwap(Task):
    name = "sponge_swap"
    instructions = ("swap the two sponges using the empty plate",)
    max_steps = 900

    def build(self, spec: mujoco.MjSpec) -> None:
        for i in range(3):
            plate(spec, f"plate{i}", PLATE_RADIUS)
        free_box(spec, SPONGES[0], SPONGE, COLOURS["blue"], mass=0.03, friction=1.3)
        free_box(spec, SPONGES[1], SPONGE, COLOURS["orange"], mass=0.03, friction=1.3)

    def bind(self, physics: Physics) -> None:
        super().bind(physics)
        self.geoms = {s: frozenset({physics.model.geom(f"{s}_geom").id}) for s in SPONGES}

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        x = PLATE_EDGE_X + PLATE_RADIUS
        self.plate_xy = [np.array([x + rng.uniform(-0.01, 0.01), y + rng.uniform(-0.01, 0.01)]) for y in PLATE_Y]
        for i, xy in enumerate(self.plate_xy):
            self.set_mocap(physics, f"plate{i}", [*xy, 0.0])
        self.start = ARRANGEMENTS[int(rng.integers(len(ARRANGEMENTS)))]
        self.empty = ({0, 1, 2} - set(self.start)).pop()
        for sponge, p in zip(SPONGES, self.start):
            xy = self.plate_xy[p] + rng.uniform(-0.015, 0.015, 2)
            self.set_free_pose(physics, sponge, [*xy, 0.012 + SPONGE[2] + 0.001], rng.uniform(-0.4, 0.4))
        self.stage = 0
        self.order: tuple[int, int] | None = None  # which sponge moved first

    def plate_of(self, physics: Physics, sponge: str) -> int | None:
        """The plate the sponge rests on, or None (in the air, held, or off every plate)."""
        p = body_pos(physics, sponge)
        if p[2] > 0.012 + SPONGE[2] + 0.015 or physics.touching(physics.finger_geoms, self.geoms[sponge]):
            return None
        for i, xy in enumerate(self.plate_xy):
            if np.linalg.norm(p[:2] - xy) < PLATE_RADIUS - 0.01:
                return i
        return None

    def _stage_goals(self, first: int) -> list[tuple[int | None, int | None]]:
        """For each stage 1..3, where (blue, orange) must rest, if `first` (0 blue, 1 orange) moves first."""
        a, b = first, 1 - first
        start = list(self.start)
        goals = []
        for mover, dest in ((a, self.empty), (b, start[a]), (a, start[b])):
            pos = list(goals[-1]) if goals else list(start)
            pos[mover] = dest
            goals.append(tuple(pos))
        return goals

    def after_step(self, physics: Physics) -> None:
        super().after_step(physics)
        where = tuple(self.plate_of(physics, s) for s in SPONGES)
        if self.order is None:
            for first in (0, 1):
                if where == self._stage_goals(first)[0]:
                    self.order, self.stage = first, 1
        if self.order is not None and self.stage < 3 and where == self._stage_goals(self.order)[self.stage]:
            self.stage += 1

    def progress(self, physics: Physics) -> float:
        return self.stage / 3.0

    def success(self, physics: Physics) -> bool:
        return self.stage == 3

    def info(self) -> dict[str, Any]:
        return {"stage": self.stage, "start_blue": self.start[0], "start_orange": self.start[1]}

    def layout(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for i, xy in enumerate(self.plate_xy):
            out[f"plate{i}_x"], out[f"plate{i}_y"] = round(float(xy[0]), 5), round(float(xy[1]), 5)
        return out

    def moves(self) -> list[tuple[int, int]]:
        """The three moves (sponge index, plate) of the swap, in the order the episode took (blue first
        until a move decides it)."""
        a = self.order if self.order is not None else 0
        b = 1 - a
        return [(a, self.empty), (b, self.start[a]), (a, self.start[b])]

    def user_goal(self, physics: Physics) -> tuple[np.ndarray | None, str]:
        """A user who remembers the plan: over the sponge to move next (the policy grasps), then
        over its plate (the policy places)."""
        if self.stage >= 3:
            return None, "done"
        sponge_i, plate_i = self.moves()[self.stage]
        sponge = SPONGES[sponge_i]
        tool = physics.tool_pos
        held = physics.grasped(self.geoms[sponge])
        goal = self.plate_xy[plate_i] if held else body_pos(physics, sponge)[:2]
        if np.linalg.norm(goal - tool[:2]) < NEAR:
            return None, f"over plate {plate_i}: the policy places" if held else f"over the {sponge}: the policy grasps"
        what = f"carry the {sponge} to plate {plate_i}" if held else f"go to the {sponge}"
        return np.array([goal[0], goal[1], float(np.clip(tool[2], 0.10, 0.25))]), what

    def expert(self, physics: Physics, rng: np.random.Generator, first: str | None = None) -> Expert:
        """Three pick-and-place moves; `first` names the sponge to move first (default: blue)."""
        a = SPONGES.index(first) if first else 0
        b = 1 - a
        moves = ((a, self.empty), (b, self.start[a]), (a, self.start[b]))
        wps = []
        for sponge_i, dest in moves:
            s = SPONGES[sponge_i]
            wps += pick_and_place(
                obj_pos=lambda p, s=s: body_pos(p, s),
                obj_yaw=lambda p, s=s: grasp_yaw(body_yaw(p, s), np.pi),
                place_pos=lambda p, d=dest: np.array([*self.plate_xy[d], 0.0]),
                place_yaw=lambda p: 0.0,
                grasp_z=0.012 + SPONGE[2],
                place_z=0.012 + 2 * SPONGE[2] + 0.02,
                carry_z=0.16,
                held=lambda p, s=s: p.grasped(self.geoms[s]),
            )
        return WaypointExpert(wps)
