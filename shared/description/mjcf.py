"""MJCF generation from the description: the whole robot in a scene, or one arm on a fixed base.

MuJoCo and Pinocchio (``pinocchio.buildModelFromMJCF``) both load these files, so the
simulation, the station's gravity model and the dashboard share one kinematic and
inertial model.

Actuators (same names as their joints, see :mod:`.names`):

* arm joints: ``general`` actuators with gain 1 and an affine bias, the MIT law
  ``tau = ctrl + biasprm[1]*q + biasprm[2]*qdot``. With ``biasprm = (0, -kp, -kd)`` and
  ``ctrl = kp*q_des + kd*dq_des + tau_ff`` that is ``kp(q_des-q) + kd(dq_des-dq) + tau_ff``,
  and MuJoCo's ``implicitfast`` integrator treats the damping term implicitly. The
  generated models carry ``biasprm = 0`` (a pure torque actuator); whoever drives them
  sets the gains. Torque is clamped to the joint's limit (``forcerange``).
* gripper: a position servo on finger 1, ``ctrl`` = finger position (half the stroke,
  0-0.035 m); finger 2 mirrors finger 1 through an equality constraint.
* base (robot model only): velocity servos on ``base_x``, ``base_y`` (world axes) and
  ``base_yaw``; a backend rotates the base-frame command by the yaw.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from . import _xml
from ._xml import sub
from .names import BASE_JOINT_NAMES, SIDES, prefixed
from .piper import PIPER, LinkSpec, PiperSpec
from .robot import ROBOT, CameraSpec, RobotDescription
from .scenes import get_scene
from .transforms import quat_wxyz, rpy_matrix

#: Offscreen framebuffer at least this big, so 640x480 cameras always fit.
MIN_OFFSCREEN = (640, 480)
TIMESTEP_S = 0.001
#: Base velocity servo gains: 20 ms to reach the commanded speed (the base's own lag is modelled in the backend).
_BASE_SERVO_TAU_S = 0.02


def _inertial(body: ET.Element, mass_kg: float, com: tuple[float, ...] | np.ndarray, inertia: np.ndarray) -> None:
    """Write an inertial as principal moments plus the rotation to the principal axes."""
    eig, vecs = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]
    sub(body, "inertial", pos=com, mass=mass_kg, diaginertia=eig, quat=quat_wxyz(vecs))


def _geoms(body: ET.Element, link: LinkSpec, side: str) -> None:
    for i, g in enumerate(link.geoms):
        cls = "robot" if g.collide else "robot_visual"
        name = prefixed(side, f"{link.name}_geom{i}")
        if g.fromto is not None:
            sub(body, "geom", name=name, type=g.kind, size=g.size, fromto=g.fromto, rgba=g.rgba, class_=cls)
        else:
            sub(body, "geom", name=name, type=g.kind, size=g.size, pos=g.pos, rgba=g.rgba, class_=cls)


def _camera(body: ET.Element, cam: CameraSpec, name: str) -> None:
    sub(body, "camera", name=name, pos=cam.pos_m, quat=cam.mujoco_quat_wxyz, fovy=cam.fovy_deg)


def _arm(parent: ET.Element, side: str, pos: tuple[float, float, float], spec: PiperSpec, wrist: CameraSpec) -> None:
    """One PiPER arm (bodies, joints, sites, wrist camera) under ``parent``, its base frame at ``pos``."""
    p = side
    joint_i = {f"joint{i + 1}": i for i in range(6)}
    bodies: dict[str, ET.Element] = {}
    current = parent
    for link in spec.links:
        is_finger = link.name.startswith("finger")
        host = bodies["gripper_base"] if is_finger else current
        if link.name == "base_link":
            body = sub(host, "body", name=prefixed(p, "base_link"), pos=pos)
        else:
            body = sub(
                host,
                "body",
                name=prefixed(p, link.name),
                pos=link.joint_pos_m,
                quat=quat_wxyz(rpy_matrix(link.joint_rpy_rad)),
            )
        _inertial(body, link.mass_kg, link.com_m, link.inertia)
        if link.joint_type == "hinge":
            i = joint_i[link.joint or ""]
            sub(
                body,
                "joint",
                name=prefixed(p, link.joint or ""),
                type="hinge",
                axis=link.joint_axis,
                range=(spec.q_min_rad[i], spec.q_max_rad[i]),
                armature=float(spec.armature_kgm2[i]),
                damping=float(spec.damping_nms[i]),
            )
        elif link.joint_type == "slide":
            sub(
                body,
                "joint",
                name=prefixed(p, link.joint or ""),
                type="slide",
                axis=link.joint_axis,
                range=(0.0, spec.finger_max_m),
                armature=spec.finger_armature_kg,
                damping=1.0,
            )
        _geoms(body, link, side)
        if link.name == "link6":
            sub(body, "site", name=prefixed(p, "flange"), pos=(0.0, 0.0, 0.0), size=(0.006,), group=_xml.SITE_GROUP)
        if link.name == "gripper_base":
            sub(body, "site", name=prefixed(p, "tcp"), pos=spec.tcp_offset_m, size=(0.008,), group=_xml.SITE_GROUP)
            # The D405 housing behind the wrist camera (visual only).
            sub(
                body,
                "geom",
                name=prefixed(p, "wrist_camera_housing"),
                type="box",
                size=(0.0115, 0.021, 0.0125),
                pos=(wrist.pos_m[0] - 0.004, 0.0, wrist.pos_m[2] - 0.014),
                rgba=(0.15, 0.15, 0.17, 1.0),
                class_="robot_visual",
            )
            _camera(body, wrist, prefixed(p, "wrist"))
        bodies[link.name] = body
        if not is_finger:
            current = body


def _arm_actuators(act: ET.Element, side: str, spec: PiperSpec) -> None:
    for i in range(6):
        name = prefixed(side, f"joint{i + 1}")
        tau = float(spec.tau_max_nm[i])
        sub(
            act,
            "general",
            name=name,
            joint=name,
            gaintype="fixed",
            gainprm=(1.0,),
            biastype="affine",
            biasprm=(0.0, 0.0, 0.0),
            forcerange=(-tau, tau),
        )
    sub(
        act,
        "position",
        name=prefixed(side, "gripper"),
        joint=prefixed(side, "finger1"),
        kp=spec.gripper_kp_npm,
        kv=spec.gripper_kv_nspm,
        ctrlrange=(0.0, spec.finger_max_m),
        forcerange=(-spec.gripper_force_max_n, spec.gripper_force_max_n),
    )


def _finger_equality(eq: ET.Element, side: str) -> None:
    sub(
        eq,
        "joint",
        name=prefixed(side, "finger_mirror"),
        joint1=prefixed(side, "finger2"),
        joint2=prefixed(side, "finger1"),
        polycoef=(0.0, 1.0, 0.0, 0.0, 0.0),
        solref=(0.005, 1.0),
    )


def _header(name: str, width: int, height: int) -> tuple[ET.Element, ET.Element]:
    root = ET.Element("mujoco", model=name)
    sub(root, "compiler", angle="radian", autolimits=True, inertiafromgeom="auto")
    sub(root, "option", timestep=TIMESTEP_S, integrator="implicitfast", gravity=(0.0, 0.0, -9.81))
    visual = sub(root, "visual")
    sub(visual, "global", offwidth=max(MIN_OFFSCREEN[0], width), offheight=max(MIN_OFFSCREEN[1], height))
    # Software rendering (llvmpipe) pays per fragment and per vertex: no shadows, no MSAA, coarser
    # tessellation of round shapes, and an untextured floor (a checker texture cost ~5 ms per three
    # 320x240 frames here).
    sub(visual, "quality", shadowsize=0, offsamples=0, numslices=16, numstacks=8, numquads=1)
    sub(visual, "map", znear=0.005, zfar=10.0)
    sub(visual, "headlight", ambient=(0.35, 0.35, 0.35), diffuse=(0.5, 0.5, 0.5), specular=(0.1, 0.1, 0.1))
    sub(root, "statistic", extent=2.0, center=(0.5, 0.0, 0.7))
    default = sub(root, "default")
    d_robot = sub(default, "default", class_="robot")
    sub(
        d_robot,
        "geom",
        group=_xml.ROBOT_GROUP,
        contype=_xml.ROBOT_CONTYPE,
        conaffinity=_xml.ROBOT_CONAFFINITY,
        friction=(1.2, 0.01, 0.001),
    )
    d_vis = sub(default, "default", class_="robot_visual")
    sub(d_vis, "geom", group=_xml.ROBOT_GROUP, contype=0, conaffinity=0)
    d_env = sub(default, "default", class_="env")
    sub(d_env, "geom", group=_xml.ENV_GROUP, contype=_xml.ENV_CONTYPE, conaffinity=_xml.ENV_CONAFFINITY)
    asset = sub(root, "asset")
    sub(asset, "material", name="floor_mat", rgba=(0.58, 0.58, 0.56, 1.0), reflectance=0.0, specular=0.1)
    world = sub(root, "worldbody")
    sub(world, "light", name="sun", directional=True, pos=(0.0, 0.0, 4.0), dir=(0.3, 0.2, -1.0), castshadow=False)
    return root, world


def _backdrop(root: ET.Element) -> None:
    """A sky behind every scene: without one, everything above the 1 m walls renders black.

    A wrist camera looking over the table lost its top quarter to black. A small gradient skybox (pale blue-grey
    above to a light horizon) is the cheapest cover MuJoCo has: about +10 % per frame with llvmpipe (paired
    measurement of three 320x240 frames on a loaded 2-core host: +20 to +38 ms on 225 to 300 ms); flat-shaded
    backdrop planes cost twice that and left gaps. No shadows, no haze settings needed.
    """
    asset = root.find("asset")
    assert asset is not None
    sub(
        asset,
        "texture",
        name="backdrop",
        type="skybox",
        builtin="gradient",
        rgb1=(0.72, 0.78, 0.86),
        rgb2=(0.93, 0.93, 0.92),
        width=8,
        height=48,
    )


def _to_text(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def _base(world: ET.Element, desc: RobotDescription) -> ET.Element:
    b = desc.base
    base = sub(world, "body", name="base", pos=(0.0, 0.0, 0.0))
    sub(base, "joint", name="base_x", type="slide", axis=(1.0, 0.0, 0.0))
    sub(base, "joint", name="base_y", type="slide", axis=(0.0, 1.0, 0.0))
    sub(base, "joint", name="base_yaw", type="hinge", axis=(0.0, 0.0, 1.0))
    hz = 0.5 * (b.chassis_z_max_m - b.chassis_z_min_m)
    cz = 0.5 * (b.chassis_z_max_m + b.chassis_z_min_m)
    lx, ly = 0.5 * b.length_m, 0.5 * b.width_m
    box_i = b.mass_kg / 3.0 * np.diag([ly**2 + hz**2, lx**2 + hz**2, lx**2 + ly**2])
    _inertial(base, b.mass_kg, (0.0, 0.0, cz), box_i)
    fp = b.footprint
    sub(
        base,
        "geom",
        name="chassis",
        type="box",
        pos=(0.5 * (fp.x_min_m + fp.x_max_m), 0.5 * (fp.y_min_m + fp.y_max_m), cz),
        size=(lx, ly, hz),
        rgba=(0.2, 0.2, 0.22, 1.0),
        class_="robot",
    )
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        x, y = sx * 0.5 * b.wheelbase_m, sy * 0.5 * b.track_m
        sub(
            base,
            "geom",
            name=f"wheel{i}",
            type="cylinder",
            fromto=(x, y - 0.035, b.wheel_radius_m, x, y + 0.035, b.wheel_radius_m),
            size=(b.wheel_radius_m,),
            rgba=(0.08, 0.08, 0.08, 1.0),
            class_="robot_visual",
        )
    li = desc.lidar
    lz = li.z_m
    sub(
        base,
        "geom",
        name="lidar_puck",
        type="cylinder",
        pos=(li.mount.x_m, li.mount.y_m, lz),
        size=(li.puck_radius_m, 0.5 * li.puck_height_m),
        rgba=(0.1, 0.1, 0.1, 1.0),
        class_="robot_visual",
    )
    sub(
        base,
        "site",
        name="lidar",
        pos=(li.mount.x_m, li.mount.y_m, lz),
        euler=(0.0, 0.0, li.mount.yaw_rad),
        size=(0.01,),
        group=_xml.SITE_GROUP,
    )
    return base


def _mast(base: ET.Element, desc: RobotDescription) -> ET.Element:
    m = desc.mast
    mast = sub(base, "body", name="mast", pos=(0.0, 0.0, 0.0))
    col_i = (
        m.mass_kg
        / 3.0
        * np.diag(
            [
                m.column_half_m[1] ** 2 + m.column_half_m[2] ** 2,
                m.column_half_m[0] ** 2 + m.column_half_m[2] ** 2,
                m.column_half_m[0] ** 2 + m.column_half_m[1] ** 2,
            ]
        )
    )
    _inertial(mast, m.mass_kg, m.column_centre_m, col_i)
    metal = (0.55, 0.57, 0.6, 1.0)
    sub(
        mast,
        "geom",
        name="mast_column",
        type="box",
        pos=m.column_centre_m,
        size=m.column_half_m,
        rgba=metal,
        class_="robot",
    )
    sub(
        mast,
        "geom",
        name="shoulder_shelf",
        type="box",
        pos=m.shelf_centre_m,
        size=m.shelf_half_m,
        rgba=metal,
        class_="robot",
    )
    sub(
        mast,
        "geom",
        name="head_bracket",
        type="box",
        pos=m.head_centre_m,
        size=m.head_half_m,
        rgba=metal,
        class_="robot",
    )
    _camera(mast, desc.camera("head"), "head")
    return mast


def robot_mjcf(scene: str = "empty", *, camera_width: int = 320, camera_height: int = 240) -> str:
    """The full robot (base, mast, both arms, cameras, lidar site) in a registered scene, as MJCF text.

    The offscreen framebuffer is sized for at least 640x480 and for the requested camera size.
    """
    sc = get_scene(scene)
    if camera_width <= 0 or camera_height <= 0:
        raise ConfigError(f"camera size must be positive, got {camera_width}x{camera_height}")
    desc = ROBOT
    root, world = _header(f"tripilot_ff_{sc.name}", camera_width, camera_height)
    _backdrop(root)
    sub(world, "geom", name="floor", type="plane", size=(0.0, 0.0, 0.05), material="floor_mat", class_="env")
    base = _base(world, desc)
    mast = _mast(base, desc)
    for side in SIDES:
        _arm(mast, side, desc.mount(side).pos_m, desc.piper, desc.camera(f"{side}_wrist"))
    sc.build(world)
    eq = sub(root, "equality")
    for side in SIDES:
        _finger_equality(eq, side)
    if sc.base_braked:
        # The base parked with its wheels braked: welded where it starts, so a push on an arm cannot turn it.
        sub(eq, "weld", name="base_brake", body1="base")
    act = sub(root, "actuator")
    for side in SIDES:
        _arm_actuators(act, side, desc.piper)
    total_mass = desc.base.mass_kg + desc.mast.mass_kg + 2 * desc.piper.total_mass_kg
    i_yaw = 5.5  # kg·m², chassis + mast + arms about the base z axis (approx.)
    b = desc.base
    for name in BASE_JOINT_NAMES:
        rot = name == "base_yaw"
        kv = (i_yaw if rot else total_mass) / _BASE_SERVO_TAU_S
        limit = b.torque_max_nm if rot else b.force_max_n
        sub(act, "velocity", name=name, joint=name, kv=kv, forcerange=(-limit, limit))
    return _to_text(root)


def arm_mjcf(floor_z_m: float = 0.0) -> str:
    """A single PiPER arm with its gripper on a fixed base at the world origin (upright, x forward).

    For Pinocchio (:class:`tripilot.shared.dynamics.ArmModel`) and simulated leader arms.
    Joint names are bare (``joint1`` ... ``joint6``, ``finger1``, ``finger2``); the wrist
    camera is ``wrist``. The floor (the desk the arm stands on) is at ``floor_z_m``: an arm clamped on
    a riser at the desk's edge reaches below its own base.
    """
    root, world = _header("piper_arm", *MIN_OFFSCREEN)
    sub(
        world,
        "geom",
        name="floor",
        type="plane",
        size=(0.0, 0.0, 0.05),
        pos=(0.0, 0.0, floor_z_m),
        material="floor_mat",
        class_="env",
    )
    wrist = ROBOT.camera("left_wrist")
    _arm(world, "", (0.0, 0.0, 0.0), PIPER, wrist)
    _finger_equality(sub(root, "equality"), "")
    _arm_actuators(sub(root, "actuator"), "", PIPER)
    return _to_text(root)


# --------------------------------------------------------------------------- files

_CACHE_LOCK = threading.Lock()
_CACHE_DIR: Path | None = None
_MODEL_KINDS = ("robot", "arm")


def _cache_dir() -> Path:
    global _CACHE_DIR
    if _CACHE_DIR is None:
        _CACHE_DIR = Path(tempfile.mkdtemp(prefix="tripilot_mjcf_"))
        atexit.register(shutil.rmtree, _CACHE_DIR, True)
    return _CACHE_DIR


def model_file(kind: str = "robot", scene: str = "empty") -> Path:
    """Write the generated MJCF into this process's cache directory and return its path.

    ``kind`` is ``robot`` (in ``scene``) or ``arm`` (``scene`` ignored). The file is
    written once per process and reused.
    """
    if kind not in _MODEL_KINDS:
        raise ConfigError(f"unknown model kind {kind!r}; valid kinds: {', '.join(_MODEL_KINDS)}")
    name = f"robot_{get_scene(scene).name}.xml" if kind == "robot" else "piper_arm.xml"
    with _CACHE_LOCK:
        path = _cache_dir() / name
        if not path.exists():
            text = robot_mjcf(scene) if kind == "robot" else arm_mjcf()
            tmp = path.with_suffix(".tmp")
            tmp.write_text(text)
            tmp.replace(path)
    return path
