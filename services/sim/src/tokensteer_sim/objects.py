"""Builders for task objects: free blocks, a bowl, plates, sponges, a banana, a drawer cabinet.

Movable objects are free bodies; fixtures (bowl, plates, cabinet) are mocap bodies, so a task can
place them per episode without recompiling. Every builder returns the body name.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .scene import WORLD_CONAFFINITY, WORLD_CONTYPE

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.8, 0.12, 0.1, 1.0),
    "yellow": (0.92, 0.78, 0.12, 1.0),
    "green": (0.15, 0.62, 0.22, 1.0),
    "blue": (0.12, 0.3, 0.85, 1.0),
    "purple": (0.55, 0.22, 0.7, 1.0),
    "orange": (0.95, 0.5, 0.1, 1.0),
    "bowl": (0.08, 0.12, 0.35, 1.0),
    "plate": (0.93, 0.93, 0.9, 1.0),
    "wood": (0.55, 0.38, 0.22, 1.0),
    "drawer": (0.78, 0.62, 0.42, 1.0),
}


def _geom(body, gtype, size, pos=(0, 0, 0), rgba=(1, 1, 1, 1), name: str | None = None, friction=(1.0, 0.005, 0.0001)):
    g = body.add_geom()
    if name:
        g.name = name
    g.type = gtype
    g.size = list(size) + [0.0] * (3 - len(size))
    g.pos = pos
    g.rgba = rgba
    g.friction = friction
    g.contype, g.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
    g.condim = 4
    return g


def free_box(spec: mujoco.MjSpec, name: str, half: tuple[float, float, float], rgba, mass: float, friction: float = 1.0) -> str:
    body = spec.worldbody.add_body()
    body.name = name
    body.add_freejoint().name = f"{name}_free"
    g = _geom(body, mujoco.mjtGeom.mjGEOM_BOX, half, rgba=rgba, name=f"{name}_geom", friction=(friction, 0.005, 0.0001))
    g.mass = mass
    return name


def banana(spec: mujoco.MjSpec, name: str = "banana") -> str:
    """A toy banana: three capsules in a gentle arc along the body's y axis, ~16 cm long."""
    body = spec.worldbody.add_body()
    body.name = name
    body.add_freejoint().name = f"{name}_free"
    yellow, tip = (0.95, 0.85, 0.2, 1.0), (0.35, 0.28, 0.1, 1.0)
    r = 0.016
    mid = _geom(body, mujoco.mjtGeom.mjGEOM_CAPSULE, (r, 0.03), rgba=yellow, name=f"{name}_mid")
    mid.quat = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # capsule axis along y
    mid.mass = 0.05
    for side in (1, -1):
        ang = np.pi / 2 + side * 0.35
        seg = _geom(body, mujoco.mjtGeom.mjGEOM_CAPSULE, (r * 0.85, 0.025),
                    pos=(0.012, side * 0.055, 0.0), rgba=yellow if side > 0 else tip, name=f"{name}_end{'ab'[side > 0]}")
        seg.quat = [np.cos(ang / 2), np.sin(ang / 2), 0, 0]
        seg.mass = 0.02
    return name


def bowl(spec: mujoco.MjSpec, name: str = "bowl", radius: float = 0.07, height: float = 0.05, walls: int = 20) -> str:
    """A round bowl (flat bottom plus a ring of wall segments), as a mocap fixture."""
    body = spec.worldbody.add_body()
    body.name = name
    body.mocap = True
    rgba = COLOURS["bowl"]
    _geom(body, mujoco.mjtGeom.mjGEOM_CYLINDER, (radius, 0.004), pos=(0, 0, 0.004), rgba=rgba)
    seg = 2 * np.pi * (radius + 0.005) / walls / 2 + 0.002
    for k in range(walls):
        a = 2 * np.pi * k / walls
        tilt = 0.25  # walls lean outwards a little
        w = _geom(body, mujoco.mjtGeom.mjGEOM_BOX, (0.005, seg, height / 2),
                  pos=((radius + 0.005 + np.sin(tilt) * height / 2) * np.cos(a), (radius + 0.005 + np.sin(tilt) * height / 2) * np.sin(a), height / 2),
                  rgba=rgba)
        q_yaw = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
        q_tilt = np.array([np.cos(-tilt / 2), 0, np.sin(-tilt / 2), 0])
        from .geometry import quat_mul

        w.quat = quat_mul(q_yaw, q_tilt)
    return name


def plate(spec: mujoco.MjSpec, name: str, radius: float = 0.09) -> str:
    body = spec.worldbody.add_body()
    body.name = name
    body.mocap = True
    _geom(body, mujoco.mjtGeom.mjGEOM_CYLINDER, (radius, 0.006), pos=(0, 0, 0.006), rgba=COLOURS["plate"])
    _geom(body, mujoco.mjtGeom.mjGEOM_CYLINDER, (radius * 0.7, 0.0005), pos=(0, 0, 0.0125), rgba=(0.85, 0.85, 0.82, 1))
    return name


DRAWER_INNER = (0.18, 0.2, 0.065)
"""Drawer interior (depth x, width y, wall height z), metres."""
DRAWER_TRAVEL = 0.17


def cabinet_with_drawer(spec: mujoco.MjSpec, name: str = "cabinet") -> tuple[str, str, str]:
    """A cabinet (mocap fixture) whose drawer slides out along -x toward the robot on a real slide joint.

    Frame: origin at the bottom of the cabinet's front face, x into the cabinet. Returns
    (cabinet body, drawer body, drawer joint); the joint is 0 when closed, DRAWER_TRAVEL fully out.
    """
    cab = spec.worldbody.add_body()
    cab.name = name
    cab.mocap = True
    wood = COLOURS["wood"]
    depth, width, height, t = DRAWER_INNER[0] + 0.03, DRAWER_INNER[1] + 0.035, DRAWER_INNER[2] + 0.04, 0.01
    _geom(cab, mujoco.mjtGeom.mjGEOM_BOX, (depth / 2, width / 2, t / 2), pos=(depth / 2, 0, t / 2), rgba=wood)  # floor
    _geom(cab, mujoco.mjtGeom.mjGEOM_BOX, (depth / 2, width / 2, t / 2), pos=(depth / 2, 0, height - t / 2), rgba=wood)  # top
    for s in (1, -1):
        _geom(cab, mujoco.mjtGeom.mjGEOM_BOX, (depth / 2, t / 2, height / 2), pos=(depth / 2, s * (width / 2 - t / 2), height / 2), rgba=wood)
    _geom(cab, mujoco.mjtGeom.mjGEOM_BOX, (t / 2, width / 2, height / 2), pos=(depth - t / 2, 0, height / 2), rgba=wood)  # back
    drawer = cab.add_body()
    drawer.name = f"{name}_drawer"
    d, w, h = DRAWER_INNER
    wall = 0.006
    drawer.pos = [-0.001, 0, t + 0.002]
    jnt = drawer.add_joint()
    jnt.name = f"{name}_slide"
    jnt.type = mujoco.mjtJoint.mjJNT_SLIDE
    jnt.axis = [-1, 0, 0]
    jnt.range = [0.0, DRAWER_TRAVEL]
    jnt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    jnt.damping = [4.0, 0.0, 0.0]
    jnt.frictionloss = 0.5
    jnt.armature = 0.05
    # A little yaw play: pushed off-centre the drawer twists, its sides bind on the cabinet and it jams.
    play = drawer.add_joint()
    play.name = f"{name}_play"
    play.type = mujoco.mjtJoint.mjJNT_HINGE
    play.axis = [0, 0, 1]
    play.pos = [d / 2, 0, 0]
    play.range = [-0.08, 0.08]
    play.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    play.stiffness = [0.3, 0.0, 0.0]
    play.damping = [0.5, 0.0, 0.0]
    play.armature = 0.01
    col = COLOURS["drawer"]
    bottom = _geom(drawer, mujoco.mjtGeom.mjGEOM_BOX, (d / 2, w / 2, wall / 2), pos=(d / 2, 0, wall / 2), rgba=col, name=f"{name}_bottom")
    bottom.mass = 0.3
    for s in (1, -1):
        _geom(drawer, mujoco.mjtGeom.mjGEOM_BOX, (d / 2, wall / 2, h / 2), pos=(d / 2, s * (w / 2 - wall / 2), h / 2), rgba=col).mass = 0.1
    _geom(drawer, mujoco.mjtGeom.mjGEOM_BOX, (wall / 2, w / 2, h / 2), pos=(d - wall / 2, 0, h / 2), rgba=col).mass = 0.1
    front_h = height - t - 0.004
    front = _geom(drawer, mujoco.mjtGeom.mjGEOM_BOX, (0.008, width / 2 - 0.004, front_h / 2), pos=(-0.008, 0, front_h / 2 - 0.002),
                  rgba=(0.85, 0.72, 0.5, 1), name=f"{name}_front")
    front.mass = 0.15
    handle = _geom(drawer, mujoco.mjtGeom.mjGEOM_BOX, (0.008, 0.04, 0.006), pos=(-0.024, 0, front_h / 2), rgba=(0.3, 0.3, 0.3, 1), name=f"{name}_handle")
    handle.mass = 0.02
    return name, drawer.name, jnt.name
