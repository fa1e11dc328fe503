"""Block tasks: block_bowl, language_blocks (around a bowl) and scattered_blocks."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from tokensteer_proto.messages import DIRECTION_VECTORS
from tokensteer_proto.robot import CONTROL_HZ

from ..errors import TaskError
from ..experts import WaypointExpert, grasp_yaw, pick_and_place
from ..objects import COLOURS, bowl, free_box
from ..physics import Physics
from .base import Expert, Task, path_efficiency, register

CUBE = (0.0225, 0.0225, 0.0225)
BAR = (0.045, 0.02, 0.02)
"""Rectangular block half sizes: 9 cm long, 4 cm square section."""
BOWL_RADIUS, BOWL_HEIGHT = 0.07, 0.05
BOWL_CENTRE = np.array([0.449, 0.0])
"""Directly under the tool at HOME_Q (the paper's layout), so the four blocks are equally far from
the start and a steering direction points straight at its block."""
DIRECTIONS = {name: DIRECTION_VECTORS[name][:2] for name in ("forward", "back", "left", "right")}
"""Where each block stands from the bowl, horizontally (the steering directions' x-y)."""
RING = {"forward": 0.20, "back": 0.15, "left": 0.20, "right": 0.20}
"""Each block's distance from the bowl centre (m). One steered second (w = 2, 1 m/s) carries the
tool ~18 cm, so blocks 20 cm out are reached, not overshot; the back block stays at 15 cm because
the expert cannot grasp closer than ~0.29 m to the robot base (x <= 0.27 failed)."""


def nominal_block_xy(direction: str) -> np.ndarray:
    """Where the `direction` block stands before the per-episode jitter (x-y, m)."""
    return BOWL_CENTRE + RING[direction] * np.asarray(DIRECTIONS[direction])


HEADING_STEPS = 5
"""The simulated user judges where the tool is heading from its last third of a second."""
NEAR = 0.03
"""A simulated user lets the policy act once the tool is this close (horizontally) to its goal (m)."""


def body_yaw(physics: Physics, body: str) -> float:
    m = physics.data.body(body).xmat.reshape(3, 3)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def body_pos(physics: Physics, body: str) -> np.ndarray:
    return physics.data.body(body).xpos.copy()


class _BlockTask(Task):
    """Shared machinery: blocks (name -> half size), an optional bowl, pick detection, ee path."""

    blocks: dict[str, tuple[tuple[float, float, float], str]]
    """name -> (half size, colour)."""
    has_bowl = True

    def __init__(self) -> None:
        super().__init__()
        self.picked: str | None = None
        self.pick_step: int | None = None
        """Index into `ee_path` of the step the block was picked."""
        self.rest_z: dict[str, float] = {}

    def build(self, spec: mujoco.MjSpec) -> None:
        if self.has_bowl:
            bowl(spec, "bowl", BOWL_RADIUS, BOWL_HEIGHT)
        for name, (half, colour) in self.blocks.items():
            free_box(spec, name, half, COLOURS[colour], mass=0.05 if half == CUBE else 0.07, friction=1.2)

    def bind(self, physics: Physics) -> None:
        super().bind(physics)
        self.geoms = {n: frozenset({physics.model.geom(f"{n}_geom").id}) for n in self.blocks}

    def reset(self, physics: Physics, rng: np.random.Generator, instruction: str | None = None) -> None:
        self.picked = None
        self.pick_step = None
        super().reset(physics, rng, instruction)
        self.rest_z = {n: float(body_pos(physics, n)[2]) for n in self.blocks}

    def after_step(self, physics: Physics) -> None:
        super().after_step(physics)
        if self.picked is None:
            for n in self.blocks:
                if body_pos(physics, n)[2] > self.rest_z.get(n, 0.0) + 0.03 and physics.grasped(self.geoms[n]):
                    self.picked = n
                    self.pick_step = len(self.ee_path) - 1
                    break

    def in_bowl(self, physics: Physics, name: str) -> bool:
        p = body_pos(physics, name)
        centre = physics.data.body("bowl").xpos
        return bool(
            np.linalg.norm(p[:2] - centre[:2]) < BOWL_RADIUS - 0.005 and p[2] < BOWL_HEIGHT + 0.01
            and not physics.touching(physics.finger_geoms, self.geoms[name])
        )

    def place_bowl_and_ring(self, physics: Physics, rng: np.random.Generator, order: list[str]) -> dict[str, str]:
        """Bowl near BOWL_CENTRE and `order` blocks at forward/back/left/right; returns block -> direction."""
        centre = BOWL_CENTRE + rng.uniform(-0.02, 0.02, 2)
        self.set_mocap(physics, "bowl", [*centre, 0.0])
        where = {}
        for name, direction in zip(order, DIRECTIONS):
            dx, dy = DIRECTIONS[direction]
            half = self.blocks[name][0]
            xy = centre + RING[direction] * np.array([dx, dy]) + rng.uniform(-0.01, 0.01, 2)
            # Bars lie tangentially so the ring stays clear of the bowl.
            yaw = (np.pi / 2 if dx else 0.0) if half != CUBE else 0.0
            self.set_free_pose(physics, name, [*xy, half[2] + 0.001], yaw + rng.uniform(-0.25, 0.25))
            where[name] = direction
        return where

    def block_expert(self, physics: Physics, block: str, aim_offset: tuple[float, float] | None = None) -> Expert:
        """The pick-and-place expert for `block`. With `aim_offset` (x, y in m) it aims that far
        from the block's centre and never retries: a deliberate miss, the lead-in of a
        demonstration that recovers from one."""
        if block not in self.blocks:
            raise TaskError(f"no block {block!r}; blocks: {sorted(self.blocks)}")
        half = self.blocks[block][0]
        symmetry = np.pi / 2 if half == CUBE else np.pi
        offset = np.array([*(aim_offset or (0.0, 0.0)), 0.0])
        return WaypointExpert(pick_and_place(
            obj_pos=lambda p: body_pos(p, block) + offset,
            obj_yaw=lambda p: grasp_yaw(body_yaw(p, block), symmetry),
            place_pos=lambda p: p.data.body("bowl").xpos.copy(),
            grasp_z=half[2] + 0.002,
            place_z=BOWL_HEIGHT + 0.05,
            held=None if aim_offset is not None else lambda p: p.grasped(self.geoms[block]),
        ))

    def info(self) -> dict[str, Any]:
        return {"picked": self.picked}

    def path_metrics(self) -> dict[str, float]:
        """Adds `pick_path_efficiency`: the paper's Table 1 MPE per trial, straight line over travelled
        tool path from the start to the moment a block is lifted (0 when none was)."""
        pick = self.pick_step
        _, to_pick = path_efficiency(self.ee_path[: pick + 1]) if pick is not None else (0.0, 0.0)
        return {**super().path_metrics(), "pick_path_efficiency": to_pick}

    def layout(self) -> dict[str, float]:
        out: dict[str, float] = {}
        names = (["bowl"] if self.has_bowl else []) + list(self.blocks)
        for name in names:
            p = body_pos(self.physics, name)
            out[f"{name}_x"], out[f"{name}_y"] = round(float(p[0]), 5), round(float(p[1]), 5)
        return out

    def heading(self, physics: Physics) -> str | None:
        """The block the tool is heading for, as a watching user would judge it: the one nearest
        where the tool will be in a second at its recent horizontal speed, or the one it hovers over
        (within 5 cm) when it barely moves; None while it hovers over none."""
        if len(self.ee_path) <= HEADING_STEPS:
            return None
        tool = physics.tool_pos[:2]
        v = (self.ee_path[-1][:2] - self.ee_path[-1 - HEADING_STEPS][:2]) * (CONTROL_HZ / HEADING_STEPS)
        blocks = {n: body_pos(physics, n)[:2] for n in self.blocks}
        if float(np.linalg.norm(v)) < 0.03:  # m/s: hovering, or going down
            near = min(blocks, key=lambda n: np.linalg.norm(blocks[n] - tool))
            return near if np.linalg.norm(blocks[near] - tool) < 0.05 else None
        ahead = tool + v * 1.0
        return min(blocks, key=lambda n: np.linalg.norm(blocks[n] - ahead))


@register
class BlockBowl(_BlockTask):
    """Four coloured cubes left/right/front/back of a bowl; the instruction does not say which."""

    name = "block_bowl"
    instructions = ("pick up the block and place it in the bowl",)
    blocks = {f"block_{c}": (CUBE, c) for c in ("red", "yellow", "green", "purple")}

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        order = list(self.blocks)
        rng.shuffle(order)
        self.direction_of = self.place_bowl_and_ring(physics, rng, order)
        self.block_in = {d: b for b, d in self.direction_of.items()}

    def success(self, physics: Physics) -> bool:
        return any(self.in_bowl(physics, b) for b in self.blocks)

    def expert(self, physics: Physics, rng: np.random.Generator, block: str | None = None, direction: str | None = None) -> Expert:
        """Pick `block` (a block name), or the block in `direction`, or one at random from `rng`."""
        if direction is not None:
            if direction not in self.block_in:
                raise TaskError(f"direction {direction!r} is not one of {sorted(self.block_in)}")
            block = self.block_in[direction]
        return self.block_expert(physics, block if block is not None else self.random_block(rng))

    def random_block(self, rng: np.random.Generator) -> str:
        """The block the expert picks when given none: one draw from `rng`."""
        return sorted(self.blocks)[int(rng.integers(len(self.blocks)))]

    def info(self) -> dict[str, Any]:
        """The block picked first (grasped and lifted 3 cm: the appendix's SIR) and the block in the
        bowl now (`placed`: the main text's "picks up and places"), each with its direction."""
        picked = self.picked
        placed = next((b for b in sorted(self.blocks) if self.in_bowl(self.physics, b)), None)
        return {"picked": picked, "picked_direction": self.direction_of.get(picked) if picked else None,
                "placed": placed, "placed_direction": self.direction_of.get(placed) if placed else None}


LANGUAGE_BLOCKS = {
    "blue_cube": (CUBE, "blue"),
    "green_cube": (CUBE, "green"),
    "blue_bar": (BAR, "blue"),
    "green_bar": (BAR, "green"),
}
LANGUAGE_TARGETS = {
    "pick up the blue cube and place it in the bowl": "blue_cube",
    "pick up the green cube and place it in the bowl": "green_cube",
    "pick up the blue rectangular block and place it in the bowl": "blue_bar",
    "pick up the green rectangular block and place it in the bowl": "green_bar",
}


@register
class LanguageBlocks(_BlockTask):
    """Blue/green cube and blue/green rectangular block around a bowl; the instruction names one."""

    name = "language_blocks"
    instructions = tuple(LANGUAGE_TARGETS)
    blocks = LANGUAGE_BLOCKS

    def choose_instruction(self, rng: np.random.Generator, instruction: str | None) -> str:
        if instruction is None:
            return self.instructions[int(rng.integers(len(self.instructions)))]
        return super().choose_instruction(rng, instruction)

    @property
    def target(self) -> str:
        return LANGUAGE_TARGETS[self.instruction]

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        order = list(self.blocks)
        rng.shuffle(order)
        self.direction_of = self.place_bowl_and_ring(physics, rng, order)

    def success(self, physics: Physics) -> bool:
        return self.in_bowl(physics, self.target)

    def expert(self, physics: Physics, rng: np.random.Generator, block: str | None = None) -> Expert:
        return self.block_expert(physics, block or self.target)

    def info(self) -> dict[str, Any]:
        return {"picked": self.picked, "target": self.target, "target_direction": self.direction_of[self.target]}

    def user_goal(self, physics: Physics) -> tuple[np.ndarray | None, str]:
        """The paper's operator: steer toward the named block only while the tool heads to (or
        holds) another one, level at the tool's height; otherwise let the policy act."""
        if self.picked == self.target:
            return None, "holding the named block"
        heading = self.picked or self.heading(physics)
        if heading is None or heading == self.target:
            return None, "not heading to a wrong block"
        target, tool = body_pos(physics, self.target), physics.tool_pos
        if np.linalg.norm(target[:2] - tool[:2]) < NEAR:
            return None, "over the named block"
        return np.array([target[0], target[1], tool[2]]), f"{'holding' if self.picked else 'heading to'} {heading}"


@register
class ScatteredBlocks(_BlockTask):
    """Four blocks at random positions and orientations; lift any one of them 8 cm."""

    name = "scattered_blocks"
    instructions = ("pick up the block",)
    blocks = {f"block_{c}": (CUBE, c) for c in ("red", "yellow", "green", "blue")}
    has_bowl = False
    LIFT = 0.08

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        placed: list[np.ndarray] = []
        for name in self.blocks:
            for _ in range(1000):
                xy = np.array([rng.uniform(0.33, 0.62), rng.uniform(-0.22, 0.22)])
                if all(np.linalg.norm(xy - o) > 0.09 for o in placed):
                    break
            placed.append(xy)
            self.set_free_pose(physics, name, [*xy, CUBE[2] + 0.001], rng.uniform(-np.pi, np.pi))

    def lifted(self, physics: Physics, name: str) -> bool:
        return bool(body_pos(physics, name)[2] > CUBE[2] + self.LIFT and physics.grasped(self.geoms[name]))

    def success(self, physics: Physics) -> bool:
        return any(self.lifted(physics, b) for b in self.blocks)

    def expert(self, physics: Physics, rng: np.random.Generator, block: str | None = None) -> Expert:
        if block is None:  # the block nearest the gripper
            tool = physics.tool_pos[:2]
            block = min(self.blocks, key=lambda b: np.linalg.norm(body_pos(physics, b)[:2] - tool))
        expert = self.block_expert(physics, block)
        expert.waypoints = expert.waypoints[:6]  # above, down, close, lift a little (retry if missed), lift
        return expert
