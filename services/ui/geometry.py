"""The robot as the dashboard draws it: MuJoCo geoms of the one description, posed by forward kinematics.

The MJCF comes from :mod:`tripilot.shared.description` (the same file the
simulator and Pinocchio load). Each drawable geom becomes one or more
instances of a unit primitive (box, cylinder, sphere); a capsule is a cylinder
plus two spheres. Instances are grouped by primitive so the browser gets a
handful of batched meshes, and a pose update is a few arrays, not one message
per geom.

Robot geoms are posed in the robot *base* frame (the planar base joints held
at zero); the dashboard moves the whole robot with one frame from odometry.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

#: Geom groups MuJoCo's own viewer shows by default; higher groups hold collision-only copies.
VISIBLE_GROUPS = (0, 1, 2)


@dataclass(frozen=True)
class UnitMesh:
    vertices: np.ndarray
    faces: np.ndarray


def _unit_meshes() -> dict[str, UnitMesh]:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=20)
    sph = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return {
        "box": UnitMesh(np.asarray(box.vertices, np.float32), np.asarray(box.faces, np.uint32)),
        "cylinder": UnitMesh(np.asarray(cyl.vertices, np.float32), np.asarray(cyl.faces, np.uint32)),
        "sphere": UnitMesh(np.asarray(sph.vertices, np.float32), np.asarray(sph.faces, np.uint32)),
    }


UNIT_MESHES = _unit_meshes()


@dataclass(frozen=True)
class InstanceGroup:
    """Instances of one unit primitive: which geom each follows, its offset along the geom's z, its scale."""

    kind: str
    geom_ids: np.ndarray
    z_offset_m: np.ndarray
    scales: np.ndarray
    colours: np.ndarray
    opacities: np.ndarray


@dataclass(frozen=True)
class GeomMeshes:
    """Geoms that are meshes in the MJCF: drawn one by one (the description uses primitives)."""

    geom_ids: tuple[int, ...]
    vertices: tuple[np.ndarray, ...]
    faces: tuple[np.ndarray, ...]
    colours: tuple[tuple[int, int, int], ...]


def body_subtree(model: mujoco.MjModel, root: int) -> set[int]:
    """Body ids of ``root`` and all its descendants."""
    out = {root}
    for b in range(root + 1, model.nbody):
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


def _rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = int(model.geom_matid[g])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return np.asarray(rgba, dtype=np.float64)


def build_groups(model: mujoco.MjModel, geom_ids: Sequence[int]) -> tuple[list[InstanceGroup], GeomMeshes]:
    """Turn geoms into instance groups (planes and height fields are skipped: the floor is a grid)."""
    acc: dict[str, list[tuple[int, float, tuple[float, float, float], np.ndarray]]] = {
        "box": [],
        "cylinder": [],
        "sphere": [],
    }
    mesh_ids: list[int] = []
    for g in geom_ids:
        t = int(model.geom_type[g])
        s = model.geom_size[g]
        rgba = _rgba(model, g)
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            acc["box"].append((g, 0.0, (2 * s[0], 2 * s[1], 2 * s[2]), rgba))
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            acc["cylinder"].append((g, 0.0, (s[0], s[0], 2 * s[1]), rgba))
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            acc["sphere"].append((g, 0.0, (s[0], s[0], s[0]), rgba))
        elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            acc["sphere"].append((g, 0.0, (s[0], s[1], s[2]), rgba))
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            acc["cylinder"].append((g, 0.0, (s[0], s[0], 2 * s[1]), rgba))
            acc["sphere"].append((g, float(s[1]), (s[0], s[0], s[0]), rgba))
            acc["sphere"].append((g, -float(s[1]), (s[0], s[0], s[0]), rgba))
        elif t == mujoco.mjtGeom.mjGEOM_MESH:
            mesh_ids.append(g)
    groups = []
    for kind, rows in acc.items():
        if not rows:
            continue
        rgba = np.array([r[3] for r in rows])
        groups.append(
            InstanceGroup(
                kind=kind,
                geom_ids=np.array([r[0] for r in rows], dtype=np.int64),
                z_offset_m=np.array([r[1] for r in rows]),
                scales=np.array([r[2] for r in rows], dtype=np.float32),
                colours=np.clip(np.round(rgba[:, :3] * 255), 0, 255).astype(np.uint8),
                opacities=rgba[:, 3].astype(np.float32),
            )
        )
    meshes = _meshes(model, mesh_ids)
    return groups, meshes


def _meshes(model: mujoco.MjModel, geom_ids: Sequence[int]) -> GeomMeshes:
    verts, faces, cols = [], [], []
    for g in geom_ids:
        mid = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        verts.append(np.asarray(model.mesh_vert[v0 : v0 + nv], np.float32))
        faces.append(np.asarray(model.mesh_face[f0 : f0 + nf], np.uint32))
        c = _rgba(model, g)
        cols.append((int(c[0] * 255), int(c[1] * 255), int(c[2] * 255)))
    return GeomMeshes(tuple(geom_ids), tuple(verts), tuple(faces), tuple(cols))


def mat_to_wxyz(mats: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 9) row-major -> unit quaternions (N, 4) w, x, y, z."""
    out = np.empty((mats.shape[0], 4))
    for i in range(mats.shape[0]):
        mujoco.mju_mat2Quat(out[i], mats[i])
    return out


def instance_poses(group: InstanceGroup, xpos: np.ndarray, xmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3), wxyz (N, 4)) of a group's instances from geom poses."""
    mats = xmat[group.geom_ids]
    pos = xpos[group.geom_ids] + mats.reshape(-1, 3, 3)[:, :, 2] * group.z_offset_m[:, None]
    return pos.astype(np.float32), mat_to_wxyz(mats).astype(np.float32)


@dataclass(frozen=True)
class FingerJoint:
    qpos_adr: int
    sign: float
    lo: float
    hi: float


class RobotKinematics:
    """The description's MJCF and the joints the dashboard sets from a RobotState.

    Not thread-safe (owns one MjData); the scene loop owns it.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        arm_joint_names: Sequence[str],
        finger_joints: Sequence[Sequence[str]],
        base_joint_names: Sequence[str],
    ) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.arm_qadr = np.array([self._qadr(n) for n in arm_joint_names], dtype=np.int64)
        self.base_qadr = np.array([self._qadr(n) for n in base_joint_names], dtype=np.int64)
        self.fingers = [self._fingers(names) for names in finger_joints]
        base_body = int(model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, base_joint_names[0])])
        root = base_body
        self.robot_bodies = body_subtree(model, root)
        visible = set(VISIBLE_GROUPS)
        self.robot_geoms = [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) in self.robot_bodies
            and int(model.geom_group[g]) in visible
            and _rgba(model, g)[3] > 0.0
        ]
        # The scene's static geometry only (the world body's geoms: walls, tables, obstacles). Loose objects
        # move, and the dashboard cannot know where they are now: drawn at their start they would mislead.
        self.env_geoms = [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) == 0
            and int(model.geom_group[g]) in visible
            and _rgba(model, g)[3] > 0.0
            and int(model.geom_type[g]) not in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD)
        ]
        self.data.qpos[:] = model.qpos0
        mujoco.mj_kinematics(model, self.data)

    def _qadr(self, name: str) -> int:
        j = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise ValueError(f"joint {name!r} is not in the robot description's MJCF")
        return int(self.model.jnt_qposadr[j])

    def _fingers(self, joint_names: Sequence[str]) -> list[FingerJoint]:
        """Finger slide joints of one gripper; a mirrored finger (range <= 0) opens towards negative values."""
        out = []
        for name in joint_names:
            j = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise ValueError(f"finger joint {name!r} is not in the robot description's MJCF")
            lo, hi = (float(x) for x in self.model.jnt_range[j])
            if not bool(self.model.jnt_limited[j]):
                lo, hi = -np.inf, np.inf
            sign = -1.0 if hi <= 0.0 < abs(lo) else 1.0
            out.append(FingerJoint(int(self.model.jnt_qposadr[j]), sign, lo, hi))
        return out

    def set_joints(self, arm_q_rad: np.ndarray, gripper_m: np.ndarray) -> None:
        """Pose the robot in its base frame (base joints at zero): arm joints and finger openings."""
        q = self.data.qpos
        q[self.base_qadr] = 0.0
        q[self.arm_qadr] = arm_q_rad
        for fingers, stroke in zip(self.fingers, gripper_m, strict=True):
            half = float(stroke) / 2.0
            for f in fingers:
                q[f.qpos_adr] = min(f.hi, max(f.lo, f.sign * half))
        mujoco.mj_kinematics(self.model, self.data)

    @property
    def xpos(self) -> np.ndarray:
        out: np.ndarray = self.data.geom_xpos
        return out

    @property
    def xmat(self) -> np.ndarray:
        out: np.ndarray = self.data.geom_xmat
        return out

    def site_pose(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            return None
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()
