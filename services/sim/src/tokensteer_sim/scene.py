"""The DROID scene as an `mujoco.MjSpec`: Panda arm from the shared URDF, a 2F-85 stand-in, a table,
two cameras and lights. Tasks add their objects to the spec before it is compiled.

Collision groups: the table and objects have contype=conaffinity=1; robot geoms have contype=2,
conaffinity=1, so the robot touches the world but never itself.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from tokensteer_proto import robot

from .geometry import look_at_quat, quat_from_rpy, yaw_quat
from .meshes import visual_parts

CONTROL_SUBSTEPS = 33
TIMESTEP = 1.0 / (robot.CONTROL_HZ * CONTROL_SUBSTEPS)
"""2.02 ms; 33 substeps make one 15 Hz control step."""

TABLE_TOP = 0.0
"""The robot base sits on the table top at the world origin; z = 0 is the table surface."""

ARM_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
ARM_KV = (160.0, 160.0, 120.0, 120.0, 35.0, 35.0, 35.0)
"""Velocity-loop gains: each joint's servo is kp * (integrated command - q) + kv * (command - qdot)."""
ARM_DAMPING = (25.0, 25.0, 25.0, 25.0, 6.0, 6.0, 6.0)
"""Passive joint damping (N m s/rad): damps the coupled joint-1/joint-3 mode so a stop settles in one period."""
ARM_FORCE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_HALF_STROKE = robot.GRIPPER_STROKE / 2
PAD_HALF = (0.011, 0.004, 0.0175)
"""Finger pad half sizes (x across, y thickness, z along the approach), centred on the tool point."""

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 1

EXTERIOR_CAMERA_POS = (-0.1, 0.72, 0.62)
EXTERIOR_CAMERA_TARGET = (0.48, -0.05, 0.08)


@dataclass(frozen=True)
class SceneNames:
    """Names the rest of the sim looks things up by."""

    arm_joints: tuple[str, ...] = robot.ARM_JOINTS
    arm_actuators: tuple[str, ...] = tuple(f"act_joint{i}" for i in range(1, 8))
    arm_velocity_actuators: tuple[str, ...] = tuple(f"vel_joint{i}" for i in range(1, 8))
    gripper_actuator: str = "act_gripper"
    finger_joints: tuple[str, str] = ("finger_left", "finger_right")
    finger_geoms: tuple[str, str] = ("pad_left", "pad_right")
    tool_site: str = "tool"
    flange_body: str = robot.FLANGE_LINK
    exterior_camera: str = "exterior"
    wrist_camera: str = "wrist"


NAMES = SceneNames()


def _floats(text: str | None, n: int = 3) -> np.ndarray:
    return np.zeros(n) if not text else np.array([float(v) for v in text.split()])


def _material(spec: mujoco.MjSpec, name: str, rgba, specular: float = 0.3, shininess: float = 0.3) -> str:
    mat = spec.add_material()
    mat.name = name
    mat.rgba = rgba
    mat.specular = specular
    mat.shininess = shininess
    return name


def _add_arm(spec: mujoco.MjSpec, desc: robot.PandaDescription, mesh_root: Path | None) -> mujoco.MjsBody:
    """Links 0..7 and the flange from the URDF (its own hand and fingers are left out)."""
    urdf = ET.parse(desc.urdf).getroot()
    links = {l.get("name"): l for l in urdf.findall("link")}
    joints = {j.find("child").get("link"): j for j in urdf.findall("joint")}
    parent_body = spec.worldbody
    body = None
    for i in range(0, 9):
        name = f"panda_link{i}"
        link = links[name]
        joint = joints.get(name)
        body = parent_body.add_body()
        body.name = name
        if joint is not None:
            origin = joint.find("origin")
            body.pos = _floats(origin.get("xyz"))
            body.quat = quat_from_rpy(_floats(origin.get("rpy")))
        body.gravcomp = 1.0
        inertial = link.find("inertial")
        if inertial is not None and float(inertial.find("mass").get("value")) > 1e-3:
            body.mass = float(inertial.find("mass").get("value"))
            body.ipos = _floats(inertial.find("origin").get("xyz"))
            ine = inertial.find("inertia").attrib
            body.fullinertia = [float(ine[k]) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]
            body.explicitinertial = True
        if joint is not None and joint.get("type") == "revolute":
            limit = joint.find("limit")
            jnt = body.add_joint()
            jnt.name = joint.get("name")
            jnt.type = mujoco.mjtJoint.mjJNT_HINGE
            jnt.axis = _floats(joint.find("axis").get("xyz"))
            jnt.range = [float(limit.get("lower")), float(limit.get("upper"))]
            jnt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            jnt.armature = 0.1
            jnt.damping = [ARM_DAMPING[i - 1], 0.0, 0.0]
        if i <= 7:
            short = f"link{i}"
            for k, part in enumerate(visual_parts(desc, short, mesh_root)):
                mesh = spec.add_mesh()
                mesh.name = f"{short}_vis{k}"
                mesh.file = str(part.path)
                geom = body.add_geom()
                geom.type = mujoco.mjtGeom.mjGEOM_MESH
                geom.meshname = mesh.name
                geom.rgba = part.rgba
                geom.contype = geom.conaffinity = 0
                geom.group = 2
                geom.density = 0
            mesh = spec.add_mesh()
            mesh.name = f"{short}_col"
            mesh.file = str(desc.mesh(short, "collision"))
            geom = body.add_geom()
            geom.name = f"{short}_col"
            geom.type = mujoco.mjtGeom.mjGEOM_MESH
            geom.meshname = mesh.name
            geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
            geom.group = 3
            geom.density = 0
            geom.rgba = [0.5, 0.5, 0.5, 1]
        parent_body = body
    return body  # panda_link8, the flange


def _box(body: mujoco.MjsBody, name: str, half, pos, rgba, collide: bool = True, robot_part: bool = False) -> mujoco.MjsGeom:
    geom = body.add_geom()
    geom.name = name
    geom.type = mujoco.mjtGeom.mjGEOM_BOX
    geom.size = half
    geom.pos = pos
    geom.rgba = rgba
    if not collide:
        geom.contype = geom.conaffinity = 0
    elif robot_part:
        geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
    return geom


def _add_gripper(spec: mujoco.MjSpec, flange: mujoco.MjsBody) -> None:
    """A parallel-jaw 2F-85 stand-in: 85 mm stroke, two coupled slide fingers, one position actuator.

    The fingertip centre (centre of the pads when closed) is exactly `robot.TOOL_OFFSET` on the flange.
    """
    base = flange.add_body()
    base.name = "gripper_base"
    base.quat = yaw_quat(robot.GRIPPER_YAW)
    base.gravcomp = 1.0
    dark, metal = [0.12, 0.12, 0.13, 1], [0.55, 0.56, 0.58, 1]
    cyl = base.add_geom()
    cyl.type = mujoco.mjtGeom.mjGEOM_CYLINDER
    cyl.size = [0.038, 0.008, 0]
    cyl.pos = [0, 0, 0.008]
    cyl.rgba = dark
    cyl.mass = 0.15
    cyl.contype, cyl.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
    housing = _box(base, "gripper_housing", [0.03, 0.055, 0.038], [0, 0, 0.054], dark, robot_part=True)
    housing.mass = 0.6
    tz = float(robot.TOOL_OFFSET[2])
    site = base.add_site()
    site.name = NAMES.tool_site
    site.pos = robot.TOOL_OFFSET
    site.size = [0.004, 0, 0]
    site.rgba = [1, 0, 0, 0]
    link_top = 0.092
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = base.add_body()
        finger.name = f"finger_{side}_body"
        finger.gravcomp = 1.0
        jnt = finger.add_joint()
        jnt.name = f"finger_{side}"
        jnt.type = mujoco.mjtJoint.mjJNT_SLIDE
        jnt.axis = [0, sign, 0]
        jnt.range = [0.0, FINGER_HALF_STROKE]
        jnt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        jnt.armature = 0.01
        jnt.damping = [2.0, 0.0, 0.0]
        arm_len = (tz - PAD_HALF[2]) - link_top
        rod = _box(finger, f"finger_{side}_link", [0.009, 0.005, arm_len / 2 + 0.004],
                   [0, sign * (PAD_HALF[1] * 2 + 0.005), link_top + arm_len / 2], metal, robot_part=True)
        rod.mass = 0.05
        pad = _box(finger, f"pad_{side}", PAD_HALF, [0, sign * PAD_HALF[1], tz], [0.2, 0.2, 0.2, 1], robot_part=True)
        pad.mass = 0.02
        pad.friction = [1.5, 0.02, 0.002]
        pad.condim = 4
        pad.solref = [0.01, 1]
        pad.solimp = [0.95, 0.99, 0.001, 0.5, 2]
    eq = spec.add_equality()
    eq.type = mujoco.mjtEq.mjEQ_JOINT
    eq.name1, eq.name2 = NAMES.finger_joints
    eq.data[0:5] = [0, 1, 0, 0, 0]
    eq.solref = [0.005, 1]
    act = spec.add_actuator()
    act.name = NAMES.gripper_actuator
    act.target = NAMES.finger_joints[0]
    act.trntype = mujoco.mjtTrn.mjTRN_JOINT
    act.set_to_position(kp=800.0, kv=40.0)
    act.ctrlrange = [0.0, FINGER_HALF_STROKE]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-40.0, 40.0]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    cam = base.add_camera()
    cam.name = NAMES.wrist_camera
    # Under the gripper (on the side away from the fingers' travel), looking along the approach at the tool point.
    cam_pos = np.array([-0.07, 0.0, 0.095])
    cam.pos = cam_pos
    cam.quat = look_at_quat(cam_pos, robot.TOOL_OFFSET + np.array([0.0, 0.0, 0.12]), up=(-1.0, 0.0, 0.0))
    cam.fovy = 75.0


def _checker_material(spec: mujoco.MjSpec, material: str, texture: str, rgb1: list[float], rgb2: list[float],
                      repeat: int):
    """A 256-px checker texture `texture` and the material `material` that tiles it `repeat` times."""
    tex = spec.add_texture()
    tex.name = texture
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    tex.rgb1, tex.rgb2 = rgb1, rgb2
    tex.width = tex.height = 256
    mat = spec.add_material()
    mat.name = material
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
    mat.texrepeat = [repeat, repeat]
    return mat


def _add_world(spec: mujoco.MjSpec, shadows: bool) -> None:
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 2048 if shadows else 0
    spec.visual.map.znear = 0.01
    _checker_material(spec, "table", "wood", [0.62, 0.5, 0.38], [0.58, 0.46, 0.35], repeat=6).specular = 0.1
    _checker_material(spec, "floor", "floor", [0.3, 0.32, 0.35], [0.25, 0.27, 0.3], repeat=8)
    world = spec.worldbody
    floor = world.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [4, 4, 0.1]
    floor.pos = [0, 0, -0.75]
    floor.material = "floor"
    table = world.add_geom()
    table.name = "table"
    table.type = mujoco.mjtGeom.mjGEOM_BOX
    table.size = [0.75, 0.9, 0.02]
    table.pos = [0.45, 0.0, TABLE_TOP - 0.02]
    for k, (pos, size) in enumerate((((1.9, 0.0, 0.5), (0.02, 2.5, 1.3)), ((0.4, -1.9, 0.5), (2.5, 0.02, 1.3)))):
        wall = world.add_geom()
        wall.name = f"wall{k}"
        wall.type = mujoco.mjtGeom.mjGEOM_BOX
        wall.size = size
        wall.pos = pos
        wall.rgba = [0.78, 0.78, 0.74, 1]
        wall.contype = wall.conaffinity = 0
    table.material = "table"
    table.friction = [1.0, 0.005, 0.0001]
    for k, (pos, diffuse, cast) in enumerate((
        ((0.4, 0.0, 1.6), (0.55, 0.55, 0.55), shadows),
        ((-0.6, 0.8, 1.2), (0.25, 0.25, 0.25), False),
        ((1.2, -0.8, 1.2), (0.2, 0.2, 0.2), False),
    )):
        light = world.add_light()
        light.name = f"light{k}"
        light.pos = pos
        light.dir = np.array([0.4, 0.0, 0.0]) - np.array(pos)
        light.diffuse = diffuse
        light.specular = [0.1, 0.1, 0.1]
        light.castshadow = cast
    cam = world.add_camera()
    cam.name = NAMES.exterior_camera
    cam.pos = EXTERIOR_CAMERA_POS
    cam.quat = look_at_quat(EXTERIOR_CAMERA_POS, EXTERIOR_CAMERA_TARGET)
    cam.fovy = 52.0


def build_spec(shadows: bool = False, mesh_root: Path | None = None) -> mujoco.MjSpec:
    """The robot scene without task objects."""
    spec = mujoco.MjSpec()
    spec.modelname = "tokensteer_droid"
    spec.compiler.degree = False
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # Parent-child contacts on: a drawer (child of its cabinet) must touch the cabinet to bind and jam.
    # Robot geoms never collide with each other whatever this flag says (contype/conaffinity).
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    _add_world(spec, shadows)
    flange = _add_arm(spec, robot.panda_description(), mesh_root)
    _add_gripper(spec, flange)
    for name, vname, jname, kp, kv, force, vmax, lo, hi in zip(
        NAMES.arm_actuators, NAMES.arm_velocity_actuators, NAMES.arm_joints, ARM_KP, ARM_KV, ARM_FORCE,
        robot.JOINT_VELOCITY_LIMIT, robot.JOINT_POSITION_LOWER, robot.JOINT_POSITION_UPPER,
    ):
        vel = spec.add_actuator()
        vel.name = vname
        vel.target = jname
        vel.trntype = mujoco.mjtTrn.mjTRN_JOINT
        vel.set_to_velocity(kv=kv)
        vel.ctrlrange = [-float(vmax), float(vmax)]
        vel.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        vel.forcerange = [-force, force]
        vel.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act = spec.add_actuator()
        act.name = name
        act.target = jname
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_intvelocity(kp=kp, kv=0.0)
        act.ctrlrange = [-float(vmax), float(vmax)]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.actrange = [float(lo), float(hi)]
        act.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-force, force]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return spec
