"""A simulated calibration rig: the MuJoCo robot before a table with a ChArUco board on it.

The scene variant is the registered scene (``empty`` by default) plus a calibration table
and a board textured with the board image OpenCV generates (written to a temporary PNG at
run time). The arms are placed kinematically (a calibration pose is static: on the rig the
arm settles before anything is captured) and each camera is rendered with
``mujoco.Renderer`` at the requested size; the intrinsics are the MuJoCo camera model's
(fx from fovy, centred principal point).

``mount_error`` displaces the *true* camera mounts in the model (a few millimetres and
degrees, in the camera's own frame) without telling the description, which is what the
solver starts from: the rehearsal of an uncalibrated rig. :meth:`true_mount` is the truth
to compare a calibration with.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import description as desc
from .detect import BoardSpec, Intrinsics, import_cv2, intrinsics_for
from .solver import camera_side, gripper_pose, nominal_mount


@dataclass(frozen=True)
class TableSpec:
    """The calibration table in the base frame (the base stays at the world origin)."""

    x_min_m: float = 0.42
    x_max_m: float = 1.0
    y_half_m: float = 0.45
    top_z_m: float = 0.75


#: Where the board lies (centre, base frame) and its yaw on the table: the default pose plan aims at it.
BOARD_CENTRE_M = (0.66, 0.0, 0.75)
BOARD_THICKNESS_M = 0.002


@dataclass(frozen=True)
class Capture:
    camera: str
    image: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    T_base_camera: np.ndarray  # ground truth, from the model


def scene_xml(
    board: BoardSpec,
    texture_png: str,
    *,
    scene: str = "empty",
    width: int = 640,
    height: int = 480,
    table: TableSpec = TableSpec(),
    board_centre_m: tuple[float, float, float] = BOARD_CENTRE_M,
    board_yaw_rad: float = 0.0,
    with_board: bool = True,
) -> str:
    """The robot in ``scene`` with the calibration table and (unless ``with_board`` is False) the board."""
    root = ET.fromstring(desc.robot_mjcf(scene, camera_width=width, camera_height=height))
    asset = root.find("asset")
    world = root.find("worldbody")
    assert asset is not None and world is not None
    t = table
    top_t = 0.015
    ET.SubElement(
        world,
        "geom",
        name="calib_table_top",
        type="box",
        pos=_f(0.5 * (t.x_min_m + t.x_max_m), 0.0, t.top_z_m - top_t),
        size=_f(0.5 * (t.x_max_m - t.x_min_m), t.y_half_m, top_t),
        rgba="0.55 0.38 0.22 1",
        group=str(desc.ENV_GROUP),
    )
    if with_board:
        ET.SubElement(asset, "texture", name="calib_board", type="2d", file=texture_png)
        ET.SubElement(asset, "material", name="calib_board", texture="calib_board", specular="0", shininess="0")
        bw, bh = board.size_m
        c, s = np.cos(0.5 * board_yaw_rad), np.sin(0.5 * board_yaw_rad)
        ET.SubElement(
            world,
            "geom",
            name="calib_board",
            type="box",
            pos=_f(board_centre_m[0], board_centre_m[1], board_centre_m[2] + 0.5 * BOARD_THICKNESS_M),
            quat=_f(c, 0.0, 0.0, s),
            size=_f(0.5 * bw, 0.5 * bh, 0.5 * BOARD_THICKNESS_M),
            material="calib_board",
            group=str(desc.ENV_GROUP),
        )
    return ET.tostring(root, encoding="unicode")


def _f(*v: float) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


@contextlib.contextmanager
def board_texture(board: BoardSpec, px_per_square: int = 120) -> Iterator[str]:
    """The board image as a temporary PNG (MuJoCo reads textures from files)."""
    cv2 = import_cv2()
    with tempfile.TemporaryDirectory(prefix="tripilot_board_") as tmp:
        path = os.path.join(tmp, "board.png")
        img = board.image(px_per_square)
        cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_GRAY2RGB))
        yield path


class SimCalibrationRig:
    """The robot, table and board in MuJoCo; arms posed kinematically, cameras rendered on demand."""

    def __init__(
        self,
        board: BoardSpec | None = None,
        *,
        cameras: tuple[str, ...] = desc.CAMERA_NAMES,
        width: int = 640,
        height: int = 480,
        mount_error: Mapping[str, np.ndarray] | None = None,
        with_board: bool = True,
        scene: str = "empty",
        board_centre_m: tuple[float, float, float] = BOARD_CENTRE_M,
    ) -> None:
        import mujoco

        os.environ.setdefault("MUJOCO_GL", "egl")
        self.board = board or BoardSpec()
        self.cameras = cameras
        self.width, self.height = width, height
        with board_texture(self.board) as png:
            xml = scene_xml(
                self.board,
                png,
                scene=scene,
                width=width,
                height=height,
                with_board=with_board,
                board_centre_m=board_centre_m,
            )
            self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_q = {s: np.array([m.joint(n).qposadr[0] for n in desc.arm_joint_names(s)]) for s in desc.SIDES}
        self._errors = {c: np.asarray(e, dtype=np.float64) for c, e in (mount_error or {}).items()}
        for cam, E in self._errors.items():
            T = nominal_mount(cam) @ E  # OpenCV-axes mount in the parent body
            cid = m.camera(self._mj_name(cam)).id
            m.cam_pos[cid] = T[:3, 3]
            m.cam_quat[cid] = desc.quat_wxyz(T[:3, :3] @ desc.R_MJ_FROM_CV)
        self._renderer: Any = mujoco.Renderer(m, height, width)
        self._depth: Any = mujoco.Renderer(m, height, width)
        self._depth.enable_depth_rendering()
        self.q: dict[str, np.ndarray] = {s: desc.PIPER.q_ready_rad.copy() for s in desc.SIDES}
        self.move_to(self.q)

    @staticmethod
    def _mj_name(camera: str) -> str:
        return camera  # the MJCF camera names are the camera names (head, left_wrist, right_wrist)

    def true_mount(self, camera: str) -> np.ndarray:
        """The mount the model really has (what a perfect calibration returns)."""
        E = self._errors.get(camera, np.eye(4))
        out: np.ndarray = nominal_mount(camera) @ E
        return out

    def move_to(self, q: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Place the arms (joint angles per side) and return what the encoders read."""
        import mujoco

        for side, qs in q.items():
            self.q[side] = np.asarray(qs, dtype=np.float64).copy()
            self.data.qpos[self._arm_q[side]] = self.q[side]
        mujoco.mj_forward(self.model, self.data)
        return {s: v.copy() for s, v in self.q.items()}

    def capture(self, depth: bool = False) -> dict[str, Capture]:
        """Render every camera at the current pose."""
        out: dict[str, Capture] = {}
        m, d = self.model, self.data
        for cam in self.cameras:
            name = self._mj_name(cam)
            self._renderer.update_scene(d, camera=name)
            rgb = self._renderer.render().copy()
            z = np.zeros((self.height, self.width))
            if depth:
                self._depth.update_scene(d, camera=name)
                z = np.asarray(self._depth.render(), dtype=np.float64).copy()
            cid = m.camera(name).id
            T = desc.T_cv_from_mujoco_camera(d.cam_xpos[cid], d.cam_xmat[cid])
            intr = intrinsics_for(float(m.cam_fovy[cid]), self.width, self.height)
            out[cam] = Capture(cam, rgb, z, intr, T)
        return out

    def true_T_base_camera(self, camera: str) -> np.ndarray:  # noqa: N802 (frame notation)
        side = camera_side(camera)
        if not side:
            return self.true_mount(camera)
        out: np.ndarray = gripper_pose(side, self.q[side]) @ self.true_mount(camera)
        return out

    def close(self) -> None:
        for r in (self._renderer, self._depth):
            with contextlib.suppress(Exception):
                r.close()

    def __enter__(self) -> SimCalibrationRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
