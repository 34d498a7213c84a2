"""The AgileX PiPER arm with its parallel gripper: kinematics, inertia, limits, primitive geometry.

Sources (the section numbers are those of the hardware-protocol notes this model was built from):

* Joint origins, masses and COMs: the newer URDF (A), ``agilexrobotics/piper_sdk@6d07cb8:
  piper_sdk/eiji/piper_description/urdf/piper_description.urdf`` (the model AgileX's own
  Pinocchio gravity compensation uses; §1.17). Its link frames coincide with the modified-DH
  frames of §1.15 (``dh_is_offset=1``) to better than 0.1 mm; ``tests/test_description.py``
  checks the flange against an independent DH implementation.
* Joint limits: the SDK software limits of §1.16.
* Velocity limits: the PiPER product specification (J1 180, J2 195, J3 180, J4-J6 225 deg/s).
  [doc only]: not enforced by any SDK code we read.
* Torque limits: J1-J3 +-32 N·m, J4-J6 +-8 N·m (§1.12, torque scaling of firmware <= S-V1.8-2).

Inertia. The URDF's inertias are not all usable (§1.17). Each one is checked by
:func:`inertia_problems` against the link's primitive shape (the same primitive the
simulation collides with) and replaced by that primitive's uniform-solid inertia when
it fails. The checks, all necessary conditions for a physical rigid body:

1. symmetric positive definite, and the principal moments satisfy the triangle
   inequality I1 + I2 >= I3;
2. radius-of-gyration bound: sqrt(I/m) about every principal axis is at most the
   radius of the sphere about the COM that encloses the link's primitive (no point of
   the body is further from an axis through the COM than that);
3. no diagonal moment exceeds 3x the uniform-solid estimate of the link's primitive
   (catches inertia taken about the joint instead of the COM, which triangle
   inequality and bound 2 can miss for long links).

Outcome (``tests/test_description.py`` pins it):

=============  ========  ==================================================================
link           inertia   why
=============  ========  ==================================================================
base_link      URDF      passes
link1          URDF      passes
link2          estimate  iyy/izz 0.0676 = 8x a 0.285 m rod, radius of gyration 0.24 m > 0.15 m;
                         minus m·d² (0.0554) it leaves 0.012: taken about joint 2 (checks 2, 3)
link3          estimate  ixx/izz 0.0135 = 5x a 0.25 m rod; about joint 3 (checks 2, 3)
link4          URDF      passes
link5          estimate  ixx/izz 0.0017 = 5x the wrist body; m·d² = 0.0014 explains it (checks 2, 3)
link6          estimate  0.007 kg with ixx 0.0015: radius of gyration 0.47 m on a 3 cm
                         flange (checks 2, 3)
gripper_base   URDF      passes (1.9x the box estimate at most: motor and rack spread out)
finger1/2      estimate  iyy = -1.13e-6 (sic) is not positive definite (check 1)
=============  ========  ==================================================================

Masses and COMs are used as written (the newer masses: about 4.7 kg with the gripper).
Gravity, the thing the feedback channels need, depends only on those.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .transforms import make_T, rpy_matrix


def _ro(values: object) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class GeomSpec:
    """One primitive shape in a link frame.

    ``kind`` is ``capsule`` or ``cylinder`` (``fromto`` end points and ``size`` = radius),
    ``box`` (``pos`` centre and ``size`` = half extents) or ``sphere`` (``pos``, ``size`` = radius).
    ``collide`` false makes it visual only.
    """

    kind: str
    size: tuple[float, ...]
    pos: Vec3 = (0.0, 0.0, 0.0)
    fromto: tuple[float, float, float, float, float, float] | None = None
    rgba: tuple[float, float, float, float] = (0.78, 0.80, 0.88, 1.0)
    collide: bool = True


@dataclass(frozen=True)
class InertiaPrimitive:
    """A uniform solid standing in for a link when estimating inertia: ``cylinder`` or ``box``.

    ``cylinder``: ``dims`` = (radius, length), ``axis`` in "xyz". ``box``: ``dims`` = full (x, y, z).
    """

    kind: str
    dims: tuple[float, ...]
    axis: str = "z"

    def inertia(self, mass_kg: float) -> np.ndarray:
        """Diagonal inertia (3,) about the centroid, link axes."""
        if self.kind == "box":
            a, b, c = self.dims
            return mass_kg / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
        r, length = self.dims
        along = 0.5 * mass_kg * r * r
        across = mass_kg * (3.0 * r * r + length * length) / 12.0
        out = np.full(3, across)
        out["xyz".index(self.axis)] = along
        return out

    def bounding_radius(self) -> float:
        """Radius of the sphere about the centroid that encloses the solid."""
        if self.kind == "box":
            return 0.5 * math.sqrt(sum(d * d for d in self.dims))
        r, length = self.dims
        return math.sqrt(r * r + 0.25 * length * length)


def inertia_matrix(i6: tuple[float, float, float, float, float, float]) -> np.ndarray:
    """URDF order (ixx, ixy, ixz, iyy, iyz, izz) to a symmetric 3x3 matrix."""
    ixx, ixy, ixz, iyy, iyz, izz = i6
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def inertia_problems(mass_kg: float, inertia: np.ndarray, primitive: InertiaPrimitive) -> list[str]:
    """Why an inertia (3x3 about the COM, link axes) cannot be the link's; empty when plausible."""
    problems: list[str] = []
    sym = 0.5 * (inertia + inertia.T)
    eig = np.linalg.eigvalsh(sym)
    if eig[0] <= 0.0:
        return [f"not positive definite (principal moments {np.array2string(eig, precision=3)})"]
    if eig[0] + eig[1] < eig[2] * (1.0 - 1e-9):
        problems.append(f"violates the triangle inequality ({eig[0]:.3g} + {eig[1]:.3g} < {eig[2]:.3g})")
    r_g = math.sqrt(float(eig[2]) / mass_kg)
    r_b = primitive.bounding_radius()
    if r_g > r_b:
        problems.append(f"radius of gyration {r_g:.3f} m exceeds the bounding radius {r_b:.3f} m")
    est = primitive.inertia(mass_kg)
    ratios = np.diag(sym) / est
    worst = int(np.argmax(ratios))
    if ratios[worst] > 3.0:
        problems.append(
            f"i{'xyz'[worst] * 2} = {sym[worst, worst]:.3g} is {ratios[worst]:.1f}x the uniform-solid estimate "
            f"{est[worst]:.3g} (about a joint, not the COM?)"
        )
    return problems


@dataclass(frozen=True)
class LinkSpec:
    """One rigid link of the arm, in its own (URDF A) frame.

    ``joint_pos_m``/``joint_rpy_rad`` place this link's frame in its parent's frame at
    joint value 0; the joint axis is the link frame's ``joint_axis``.
    """

    name: str
    joint: str | None
    joint_type: str  # "hinge", "slide" or "fixed"
    joint_pos_m: Vec3
    joint_rpy_rad: Vec3
    joint_axis: Vec3
    mass_kg: float
    com_m: Vec3
    urdf_inertia: tuple[float, float, float, float, float, float]
    primitive: InertiaPrimitive
    geoms: tuple[GeomSpec, ...]

    @property
    def inertia_problems(self) -> list[str]:
        return inertia_problems(self.mass_kg, inertia_matrix(self.urdf_inertia), self.primitive)

    @property
    def inertia_source(self) -> str:
        return "estimate" if self.inertia_problems else "urdf"

    @property
    def inertia(self) -> np.ndarray:
        """The 3x3 inertia about the COM (link axes) the models use: URDF if plausible, else the estimate."""
        if self.inertia_problems:
            return np.diag(self.primitive.inertia(self.mass_kg))
        return inertia_matrix(self.urdf_inertia)

    @property
    def T_parent_link(self) -> np.ndarray:  # noqa: N802 (frame notation T_a_b)
        return make_T(rpy_matrix(self.joint_rpy_rad), self.joint_pos_m)


_GREY = (0.78, 0.80, 0.88, 1.0)
_DARK = (0.25, 0.26, 0.30, 1.0)
_PAD = (0.12, 0.12, 0.12, 1.0)

#: Distance from the flange (link6 / gripper_base frame) to the finger joint frames, URDF (A) joint7/joint8.
FINGER_FRAME_Z_M = 0.1358

#: The arm chain, base to fingertip. Finger frames are our own (gripper-aligned, origin at the
#: URDF's joint7/8 origin); their COMs are the URDF's transformed into them.
LINKS: tuple[LinkSpec, ...] = (
    LinkSpec(
        "base_link",
        None,
        "fixed",
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        1.02,
        (-0.00473641, 2.568e-05, 0.04145152),
        (0.00267433, -7.3e-07, -0.00017389, 0.00282612, 4e-07, 0.00089624),
        InertiaPrimitive("cylinder", (0.05, 0.10)),
        (GeomSpec("cylinder", (0.05,), fromto=(0, 0, 0.0, 0, 0, 0.088), rgba=_DARK),),
    ),
    LinkSpec(
        "link1",
        "joint1",
        "hinge",
        (0.0, 0.0, 0.123),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        0.71,
        (0.00032, -0.00041, -0.00348),
        (0.00050027, 7.8e-07, 6.26e-06, 0.00040879, 4.62e-06, 0.00045802),
        InertiaPrimitive("cylinder", (0.045, 0.07)),
        (
            GeomSpec("cylinder", (0.045,), fromto=(0, 0, -0.035, 0, 0, 0.015), rgba=_GREY),
            GeomSpec("cylinder", (0.04,), fromto=(0, -0.045, 0, 0, 0.045, 0), rgba=_GREY),
        ),
    ),
    LinkSpec(
        "link2",
        "joint2",
        "hinge",
        (0.0, 0.0, 0.0),
        (1.5708, -0.1359, -3.1416),
        (0.0, 0.0, 1.0),
        1.16,
        (0.21852, -0.00861, 0.00126),
        (0.00111915, 0.00182916, 0.00019233, 0.06763251, 7.67e-06, 0.067559),
        InertiaPrimitive("cylinder", (0.03, 0.285), axis="x"),
        (
            GeomSpec("capsule", (0.03,), fromto=(0.0, 0, 0, 0.285, 0, 0), rgba=_GREY),
            GeomSpec("cylinder", (0.035,), fromto=(0.285, 0, -0.035, 0.285, 0, 0.035), rgba=_GREY),
        ),
    ),
    LinkSpec(
        "link3",
        "joint3",
        "hinge",
        (0.28503, 0.0, 0.0),
        (0.0, 0.0, -1.7939),
        (0.0, 0.0, 1.0),
        0.5,
        (-0.01999, -0.14808, -0.00053),
        (0.01347608, 0.00161034, 6.6e-07, 0.00046377, 1.62e-06, 0.01363321),
        InertiaPrimitive("cylinder", (0.025, 0.25), axis="y"),
        (GeomSpec("capsule", (0.025,), fromto=(0.0, 0.0, 0, -0.02, -0.2, 0), rgba=_GREY),),
    ),
    LinkSpec(
        "link4",
        "joint4",
        "hinge",
        (-0.021984, -0.25075, 0.0),
        (1.5708, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        0.38,
        (0.00013, -0.00076, -0.00394),
        (0.00017844, 6.2e-07, 6.7e-07, 0.00018914, 4.08e-06, 0.00014613),
        InertiaPrimitive("cylinder", (0.03, 0.06)),
        (
            GeomSpec("cylinder", (0.03,), fromto=(0, 0, -0.05, 0, 0, 0.0), rgba=_GREY),
            GeomSpec("cylinder", (0.03,), fromto=(0, -0.03, 0, 0, 0.03, 0), rgba=_GREY),
        ),
    ),
    LinkSpec(
        "link5",
        "joint5",
        "hinge",
        (0.0, 0.0, 0.0),
        (-1.5708, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        0.383,
        (0.00018, -0.06104, -0.00227),
        (0.00172318, 2.59e-06, 1.0e-07, 0.00017936, 9.9e-06, 0.00171172),
        InertiaPrimitive("cylinder", (0.03, 0.09), axis="y"),
        (GeomSpec("capsule", (0.028,), fromto=(0, -0.02, 0, 0, -0.075, 0), rgba=_GREY),),
    ),
    LinkSpec(
        "link6",
        "joint6",
        "hinge",
        (8.8259e-05, -0.091, 0.0),
        (1.5708, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        0.007,
        (-3e-05, 6e-05, 0.04618),
        (0.00152112, 2.02e-06, 2.61e-06, 0.00138626, 2e-08, 0.00031152),
        InertiaPrimitive("cylinder", (0.03, 0.01)),
        (GeomSpec("cylinder", (0.032,), fromto=(0, 0, -0.012, 0, 0, 0.0), rgba=_DARK),),
    ),
    LinkSpec(
        "gripper_base",
        None,
        "fixed",
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 1.0),
        0.45,
        (-0.00018381, 8.05e-05, 0.03214367),
        (0.00092934, 3.4e-07, -7.38e-06, 0.00071447, 5e-08, 0.00039442),
        InertiaPrimitive("box", (0.06, 0.10, 0.08)),
        (GeomSpec("box", (0.03, 0.05, 0.04), pos=(0.0, 0.0, 0.04), rgba=_GREY),),
    ),
    LinkSpec(
        "finger1",
        "finger1",
        "slide",
        (0.0, 0.0, FINGER_FRAME_Z_M),
        (0.0, 0.0, 0.0),
        (0.0, -1.0, 0.0),
        0.025,
        (0.00065123, -0.00972259, -0.04919299),
        (7.371e-05, -1.13e-06, 2.1e-07, -1.13e-06, -1.372e-05, 7.47e-05),
        InertiaPrimitive("box", (0.02, 0.01, 0.06)),
        (GeomSpec("box", (0.01, 0.005, 0.028), pos=(0.0, -0.005, -0.028), rgba=_PAD),),
    ),
    LinkSpec(
        "finger2",
        "finger2",
        "slide",
        (0.0, 0.0, FINGER_FRAME_Z_M),
        (0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        0.025,
        (-0.00065123, 0.00972259, -0.04919299),
        (7.371e-05, -1.13e-06, 2.1e-07, -1.13e-06, -1.372e-05, 7.47e-05),
        InertiaPrimitive("box", (0.02, 0.01, 0.06)),
        (GeomSpec("box", (0.01, 0.005, 0.028), pos=(0.0, 0.005, -0.028), rgba=_PAD),),
    ),
)


def _deg(values: tuple[float, ...]) -> np.ndarray:
    return _ro([math.radians(v) for v in values])


@dataclass(frozen=True, eq=False)
class PiperSpec:
    """Everything about one PiPER arm a controller or a model needs. Arrays are read-only, joint 1-6.

    ``armature_kgm2`` is the reflected rotor inertia per joint. Not published; estimated
    from a ~2e-5 kg·m² rotor behind a ~40:1 reduction on J1-J3 and a smaller motor on
    J4-J6. It also keeps the light wrist joints stable under stiff position gains at 1 ms.
    ``damping_nms`` is a small viscous joint friction (estimate).
    """

    q_min_rad: np.ndarray = field(default_factory=lambda: _ro([-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439]))
    q_max_rad: np.ndarray = field(default_factory=lambda: _ro([2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439]))
    # [doc only] PiPER product specification, not enforced by the SDK.
    dq_max_radps: np.ndarray = field(default_factory=lambda: _deg((180.0, 195.0, 180.0, 225.0, 225.0, 225.0)))
    tau_max_nm: np.ndarray = field(default_factory=lambda: _ro([32.0, 32.0, 32.0, 8.0, 8.0, 8.0]))
    armature_kgm2: np.ndarray = field(default_factory=lambda: _ro([0.03, 0.03, 0.03, 0.01, 0.01, 0.01]))
    #: The one wire-to-joint MIT gain mapping of every simulated PiPER (MuJoCo followers, simulated leaders,
    #: simulated firmware): joint kp [N·m/rad] = wire kp x mit_kp_scale, joint kd = wire kd x mit_kd_scale.
    #: Why and how it was chosen: services/robot/mujoco_backend.py and docs/design.md (the appendix's follower gains).
    mit_kp_scale: tuple[float, ...] = (100.0, 200.0, 100.0, 15.0, 15.0, 15.0)
    mit_kd_scale: tuple[float, ...] = (45.0, 60.0, 25.0, 2.5, 2.5, 2.5)
    damping_nms: np.ndarray = field(default_factory=lambda: _ro([0.1, 0.1, 0.1, 0.02, 0.02, 0.02]))
    #: The folded rest pose the arm powers up in (J2 and J3 sit on their limits).
    q_rest_rad: np.ndarray = field(default_factory=lambda: _ro(np.zeros(6)))
    #: A ready pose: TCP 0.32 m ahead of the arm base and 0.10 m above it (0.15 m over a 0.75 m table,
    #: clear of the objects on it), gripper pitched 60 deg down, wrist camera on top looking at the table.
    q_ready_rad: np.ndarray = field(default_factory=lambda: _ro([0.0, 1.422, -0.726, 0.0, 0.439, 0.0]))
    gripper_min_m: float = 0.0
    gripper_max_m: float = 0.07
    finger_max_m: float = 0.035
    #: Gripper position servo: finger stiffness, damping, force limit per finger (estimates;
    #: PiPER's gripper command carries up to 5 N·m of effort, see GRIPPER_EFFORT_LEVER_M).
    gripper_kp_npm: float = 2000.0
    gripper_kv_nspm: float = 25.0
    gripper_force_max_n: float = 40.0
    finger_armature_kg: float = 0.05
    #: Tool centre point in the flange frame: between the finger pads, 16 mm short of the
    #: fingertips (pads span 0.080-0.136 m from the flange).
    tcp_offset_m: np.ndarray = field(default_factory=lambda: _ro([0.0, 0.0, 0.12]))
    links: tuple[LinkSpec, ...] = LINKS

    @property
    def total_mass_kg(self) -> float:
        return float(sum(link.mass_kg for link in self.links))

    def link(self, name: str) -> LinkSpec:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(f"no PiPER link {name!r}; links: {', '.join(lk.name for lk in self.links)}")


PIPER = PiperSpec()

#: Reported gripper effort (N·m) per newton of finger force: chosen so the 40 N force limit
#: reads 4 N·m, inside the 0-5 N·m range of PiPER's gripper effort field (§1.6, §1.11).
GRIPPER_EFFORT_LEVER_M = 0.1


def arm_link_poses(q_rad: np.ndarray, gripper_m: float = 0.0, spec: PiperSpec = PIPER) -> dict[str, np.ndarray]:
    """Every link frame (4x4) in the arm base frame, plus ``"tcp"``; plain numpy, no Pinocchio.

    For consumers that only need poses (dashboard, camera extrinsics). For Jacobians,
    gravity and IK use :class:`tripilot.shared.dynamics.ArmModel`.
    """
    q = np.asarray(q_rad, dtype=np.float64)
    if q.shape != (6,):
        raise ValueError(f"q_rad must have shape (6,), got {q.shape}")
    finger = 0.5 * float(np.clip(gripper_m, spec.gripper_min_m, spec.gripper_max_m))
    poses: dict[str, np.ndarray] = {}
    T = np.eye(4)
    joint_index = {j: i for i, j in enumerate(("joint1", "joint2", "joint3", "joint4", "joint5", "joint6"))}
    for link in spec.links:
        if link.name.startswith("finger"):
            parent = poses["gripper_base"]
            T_j = np.eye(4)
            T_j[:3, 3] = np.asarray(link.joint_axis) * finger
            poses[link.name] = parent @ link.T_parent_link @ T_j
            continue
        T = T @ link.T_parent_link
        if link.joint in joint_index:
            c, s = math.cos(q[joint_index[link.joint]]), math.sin(q[joint_index[link.joint]])
            Rz = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
            T = T @ Rz
        poses[link.name] = T
    poses["tcp"] = poses["gripper_base"] @ make_T(None, spec.tcp_offset_m)
    return poses
