"""The 3D scene: robot, odometry trail, lidar, clearance ring, command/cue arrows, hands, reachability.

Scene tree (viser names; z up, metres)::

    /env                    static simulation geometry (optional; the odometry frame)
    /trail                  odometry trail (odometry frame)
    /base                   the robot base, posed from RobotState.base_pose
      /base/robot/<kind>    robot geoms as batched unit primitives (posed in the base frame)
      /base/lidar           last scan, coloured by range
      /base/clearance       clearance profile r(d) as a ring around the footprint
      /base/arrow/<name>    commanded twist (total, pedal, intent, yaw), pedal resistance, guidance
      /base/hand_<side>     end-effector markers with their m̂
      /base/field_<side>    the arm's manipulability field (toggle), at the arm's base
      /base/target_<side>   virtual operator gizmos (only while the browser drives)

Everything under /base moves with one frame update, so a base move costs one
message however much is drawn on it. All methods run in the ui loop's thread.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import viser

from tripilot.shared import messages as m

from .config import SceneConfig
from .geometry import (
    UNIT_MESHES,
    GeomMeshes,
    InstanceGroup,
    RobotKinematics,
    build_groups,
    instance_poses,
    mat_to_wxyz,
)
from .overlay import ArmField, ReachColours, colour_m_hat, workspace_grid

log = logging.getLogger(__name__)

_ARROW_COLOURS = {
    "twist": (30, 30, 30),
    "pedal": (67, 99, 216),
    "intent": (60, 180, 75),
    "yaw": (145, 30, 180),
    "resistance": (230, 25, 75),
    "guide_left": (245, 130, 49),
    "guide_right": (245, 130, 49),
}


def yaw_wxyz(yaw_rad: float) -> np.ndarray:
    return np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])


def range_colours(ranges_m: np.ndarray, near_m: float = 0.3, far_m: float = 6.0) -> np.ndarray:
    """Lidar colours by range: red near, through yellow and green, to blue far."""
    t = np.clip((np.asarray(ranges_m) - near_m) / (far_m - near_m), 0.0, 1.0)
    xs = np.array([0.0, 0.25, 0.5, 1.0])
    stops = np.array([[230, 25, 45], [245, 200, 40], [60, 180, 75], [40, 90, 220]], dtype=np.float64)
    return np.stack([np.interp(t, xs, stops[:, c]) for c in range(3)], axis=-1).astype(np.uint8)


def lidar_points_base(scan: m.LidarScan, z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Valid beams of a scan as base-frame points (N, 3) and their ranges (range 0 = invalid beam)."""
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    ok = (r > 0.0) & (r >= scan.range_min_m) & (r <= scan.range_max_m)
    a = np.asarray(scan.angles_rad, dtype=np.float64)[ok] + scan.mount.yaw_rad
    rr = r[ok]
    pts = np.stack([scan.mount.x_m + rr * np.cos(a), scan.mount.y_m + rr * np.sin(a), np.full(rr.shape, z_m)], -1)
    return pts, rr


def box_exit_distance(box: m.Box2D, angles_rad: np.ndarray) -> np.ndarray:
    """Distance from the base origin to a box's boundary along each direction (origin inside the box)."""
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-12, box.x_max_m / c, np.where(c < -1e-12, box.x_min_m / c, np.inf))
        ty = np.where(s > 1e-12, box.y_max_m / s, np.where(s < -1e-12, box.y_min_m / s, np.inf))
    out: np.ndarray = np.maximum(np.minimum(tx, ty), 0.0)
    return out


def clearance_ring(profile: m.ClearanceProfile, z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The outline pushed out by r(d): ring vertices (n, 3) in the base frame and r per vertex."""
    ang = profile.bin_angles_rad()
    outline = box_exit_distance(profile.footprint, ang)
    if profile.carried_box is not None:
        outline = np.maximum(outline, box_exit_distance(profile.carried_box, ang))
    r = np.asarray(profile.clearance_m, dtype=np.float64)
    d = outline + r
    return np.stack([d * np.cos(ang), d * np.sin(ang), np.full(ang.shape, z_m)], -1), r


def clearance_colours(r_m: np.ndarray, r_min_m: float, r_far_m: float, max_range_m: float) -> np.ndarray:
    """Red inside r_min (resistance on), yellow up to r_far, green beyond, grey where nothing was seen."""
    out = np.empty((r_m.shape[0], 3), dtype=np.uint8)
    out[:] = (60, 180, 75)
    out[r_m < r_far_m] = (245, 200, 40)
    out[r_m < r_min_m] = (230, 25, 45)
    out[r_m >= max_range_m - 1e-6] = (170, 170, 170)
    return out


@dataclass(frozen=True)
class HandState:
    """One end effector as drawn: where it is (base frame) and its m̂ (None if unknown)."""

    pos_m: np.ndarray
    m_hat: float | None


class DashboardScene:
    """Owns every scene node; the ui loop calls the ``update_*`` methods."""

    def __init__(
        self,
        server: viser.ViserServer,
        cfg: SceneConfig,
        kin: RobotKinematics,
        env_kin: RobotKinematics | None,
        arms: Sequence[ArmField],
        sides: Sequence[str],
        *,
        lidar_z_m: float,
        footprint: m.Box2D,
        r_min_m: float,
        r_far_m: float,
        colours: ReachColours,
    ) -> None:
        self.server = server
        self.cfg = cfg
        self.kin = kin
        self.arms = tuple(arms)
        self.lidar_z_m = lidar_z_m
        self.r_min_m = r_min_m
        self.r_far_m = r_far_m
        self.colours = colours
        sc = server.scene
        sc.set_up_direction("+z")
        if cfg.lighting == "lights":
            sc.configure_environment_map(None)
            sc.configure_default_lights(enabled=True, cast_shadow=False)
        sc.add_grid("/grid", width=20.0, height=20.0, cell_size=0.5, section_size=1.0, plane="xy", position=(0, 0, 0))
        self.base = sc.add_frame("/base", show_axes=True, axes_length=0.25, axes_radius=0.008)
        fp = footprint
        sc.add_box(
            "/base/footprint",
            color=(120, 120, 120),
            dimensions=(fp.x_max_m - fp.x_min_m, fp.y_max_m - fp.y_min_m, 0.002),
            wireframe=True,
            position=((fp.x_max_m + fp.x_min_m) / 2, (fp.y_max_m + fp.y_min_m) / 2, 0.001),
        )
        self.groups, self.meshes = build_groups(kin.model, kin.robot_geoms)
        kin.set_joints(np.zeros(kin.arm_qadr.size), np.zeros(len(kin.fingers)))
        self.robot_handles = [self._add_group(f"/base/robot/{g.kind}", g, kin) for g in self.groups]
        self.mesh_handles = self._add_meshes("/base/robot/mesh", self.meshes, kin)
        #: The simulation scene's static geometry (walls, tables, obstacles), in the world (odometry) frame.
        self.env_groups: list[InstanceGroup] = []
        self.env_handles: list[viser.BatchedMeshHandle] = []
        if env_kin is not None:
            self.env_groups, env_meshes = build_groups(env_kin.model, env_kin.env_geoms)
            self.env_handles = [self._add_group(f"/env/{g.kind}", g, env_kin) for g in self.env_groups]
            self._add_meshes("/env/mesh", env_meshes, env_kin)
            log.info("scene geometry: %d static geoms drawn", len(env_kin.env_geoms))
        self.lidar = sc.add_point_cloud(
            "/base/lidar", np.zeros((1, 3)), (0, 0, 0), point_size=0.03, point_shape="circle", visible=False
        )
        self.ring = sc.add_line_segments(
            "/base/clearance", np.zeros((1, 2, 3)), (0, 0, 0), thickness=0.015, visible=False
        )
        self.arrows = {
            name: sc.add_arrows(
                f"/base/arrow/{name}",
                np.zeros((1, 2, 3)),
                colour,
                shaft_radius=0.012,
                head_radius=0.03,
                head_length=0.06,
                visible=False,
            )
            for name, colour in _ARROW_COLOURS.items()
        }
        self.sides = tuple(sides)
        self.hands = {
            side: sc.add_icosphere(f"/base/hand_{side}", radius=0.025, color=(90, 90, 90), visible=False)
            for side in self.sides
        }
        self.hand_labels = {
            side: sc.add_label(f"/base/hand_{side}/label", side, position=(0.0, 0.0, 0.05), font_screen_scale=0.8)
            for side in self.sides
        }
        self.field_clouds = {arm.name: self._add_field(arm) for arm in self.arms}
        self.field_mode = "off"
        self.trail = sc.add_line_segments("/trail", np.zeros((1, 2, 3)), (40, 90, 220), thickness=0.01, visible=False)
        self._trail_pts: deque[tuple[float, float, float]] = deque()
        self.show_trail = True
        self._last_joints: np.ndarray | None = None
        self._last_pose: tuple[float, float, float] | None = None
        self._last_scan_seq = -1
        self._last_clear_seq = -1
        self._label_text: dict[str, str] = {}
        self._hand_colour: dict[str, tuple[int, int, int]] = {}
        self.updates = {"robot": 0, "base": 0, "lidar": 0, "clearance": 0, "arrows": 0}

    # -- construction helpers --------------------------------------------------------

    def _add_group(self, name: str, g: InstanceGroup, kin: RobotKinematics) -> viser.BatchedMeshHandle:
        mesh = UNIT_MESHES[g.kind]
        pos, wxyz = instance_poses(g, kin.xpos, kin.xmat)
        return self.server.scene.add_batched_meshes_simple(
            name,
            mesh.vertices,
            mesh.faces,
            batched_wxyzs=wxyz,
            batched_positions=pos,
            batched_scales=g.scales,
            batched_colors=g.colours,
            batched_opacities=g.opacities if np.any(g.opacities < 1.0) else None,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            flat_shading=g.kind == "box",
        )

    def _add_meshes(self, prefix: str, meshes: GeomMeshes, kin: RobotKinematics) -> list[viser.MeshHandle]:
        """Mesh geoms (none in today's description, which uses primitives): one mesh node each."""
        handles = []
        for i, g in enumerate(meshes.geom_ids):
            wxyz = mat_to_wxyz(kin.xmat[g].reshape(1, 9))[0]
            handles.append(
                self.server.scene.add_mesh_simple(
                    f"{prefix}_{i}",
                    meshes.vertices[i],
                    meshes.faces[i],
                    color=meshes.colours[i],
                    wxyz=wxyz,
                    position=kin.xpos[g],
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
        return handles

    def _add_field(self, arm: ArmField) -> tuple[viser.FrameHandle, np.ndarray, np.ndarray, viser.PointCloudHandle]:
        """Evaluate the arm's field once on a grid in its base frame (it is static there)."""
        pts = workspace_grid(arm, self.cfg.field_step_m)
        vals = np.clip(np.asarray(arm.field(pts), dtype=np.float64).reshape(-1), 0.0, None)
        keep = vals >= self.cfg.field_min
        pts, vals = pts[keep], vals[keep]
        T = arm.T_base_armbase
        wxyz = mat_to_wxyz(T[:3, :3].reshape(1, 9))[0]
        frame = self.server.scene.add_frame(f"/base/field_{arm.name}", show_axes=False, wxyz=wxyz, position=T[:3, 3])
        cloud = self.server.scene.add_point_cloud(
            f"/base/field_{arm.name}/points",
            pts.astype(np.float32),
            colour_m_hat(vals, self.colours),
            point_size=self.cfg.field_step_m * 0.35,
            point_shape="circle",
            visible=False,
        )
        log.info("reachability view of %s arm: %d grid points with m̂ >= %.2f", arm.name, len(vals), self.cfg.field_min)
        return frame, pts, vals, cloud

    # -- updates ---------------------------------------------------------------------

    def update_robot(self, state: m.RobotState, now_s: float) -> None:
        """Base frame from odometry, robot geoms from joints (only what changed), trail."""
        p = state.base_pose
        pose = (p.x_m, p.y_m, p.yaw_rad)
        if self._last_pose is None or max(abs(a - b) for a, b in zip(pose, self._last_pose, strict=True)) > 1e-4:
            self.base.position = (p.x_m, p.y_m, 0.0)
            self.base.wxyz = yaw_wxyz(p.yaw_rad)
            self._last_pose = pose
            self.updates["base"] += 1
            self._extend_trail(p.x_m, p.y_m, now_s)
        joints = np.concatenate([state.arm_q_rad, state.gripper_m])
        if self._last_joints is None or float(np.max(np.abs(joints - self._last_joints))) > 1e-4:
            self.kin.set_joints(state.arm_q_rad, state.gripper_m)
            for g, h in zip(self.groups, self.robot_handles, strict=True):
                pos, wxyz = instance_poses(g, self.kin.xpos, self.kin.xmat)
                h.batched_positions = pos
                h.batched_wxyzs = wxyz
            for gid, mh in zip(self.meshes.geom_ids, self.mesh_handles, strict=True):
                mh.position = self.kin.xpos[gid]
                mh.wxyz = mat_to_wxyz(self.kin.xmat[gid].reshape(1, 9))[0]
            self._last_joints = joints
            self.updates["robot"] += 1

    def _extend_trail(self, x: float, y: float, now_s: float) -> None:
        if self.cfg.trail_s <= 0:
            return
        pts = self._trail_pts
        if pts and math.hypot(x - pts[-1][0], y - pts[-1][1]) < self.cfg.trail_step_m:
            return
        pts.append((x, y, now_s))
        while pts and now_s - pts[0][2] > self.cfg.trail_s:
            pts.popleft()
        if len(pts) >= 2:
            arr = np.array([(a, b, 0.01) for a, b, _ in pts], dtype=np.float32)
            self.trail.points = np.stack([arr[:-1], arr[1:]], axis=1)
            if self.show_trail and not self.trail.visible:
                self.trail.visible = True

    def set_trail_visible(self, on: bool) -> None:
        self.show_trail = on
        self.trail.visible = on and len(self._trail_pts) >= 2

    def new_scan(self, scan: m.LidarScan) -> bool:
        return scan.header.seq != self._last_scan_seq

    def new_clearance(self, profile: m.ClearanceProfile) -> bool:
        return profile.header.seq != self._last_clear_seq

    def update_lidar(self, scan: m.LidarScan | None) -> None:
        if scan is None:
            self.lidar.visible = False
            return
        if scan.header.seq == self._last_scan_seq:
            return
        self._last_scan_seq = scan.header.seq
        pts, r = lidar_points_base(scan, self.lidar_z_m)
        if pts.shape[0] == 0:
            self.lidar.visible = False
            return
        self.lidar.points = pts.astype(np.float32)
        self.lidar.colors = range_colours(r)
        self.lidar.visible = True
        self.updates["lidar"] += 1

    def update_clearance(self, profile: m.ClearanceProfile | None) -> None:
        if profile is None:
            self.ring.visible = False
            return
        if profile.header.seq == self._last_clear_seq:
            return
        self._last_clear_seq = profile.header.seq
        ring, r = clearance_ring(profile, 0.03)
        nxt = np.roll(ring, -1, axis=0)
        cols = clearance_colours(r, self.r_min_m, self.r_far_m, profile.max_range_m)
        self.ring.points = np.stack([ring, nxt], axis=1).astype(np.float32)
        self.ring.colors = np.stack([cols, cols], axis=1)
        self.ring.visible = True
        self.updates["clearance"] += 1

    def _arrow(self, name: str, start: np.ndarray, vec: np.ndarray, min_len_m: float = 0.01) -> None:
        h = self.arrows[name]
        length = float(np.linalg.norm(vec))
        if length < min_len_m:
            if h.visible:
                h.visible = False
            return
        h.points = np.array([[start, start + vec]], dtype=np.float32)
        h.head_length = min(0.06, 0.4 * length)
        if not h.visible:
            h.visible = True

    def update_arrows(
        self,
        command: m.WholeBodyCommand | None,
        pedal: m.PedalCue | None,
        guidance: m.GuidanceCue | None,
        hands: dict[str, HandState],
    ) -> None:
        """Commanded twist (total, pedal, intent, yaw rate), pedal resistance, guidance vectors."""
        k = self.cfg.arrow_scale_s
        z = np.array([0.0, 0.0, 0.35])
        zero = np.zeros(3)
        if command is not None:
            for name, tw, dz in (
                ("twist", command.base_twist, 0.0),
                ("pedal", command.base_twist_pedal, 0.03),
                ("intent", command.base_twist_intent, 0.06),
            ):
                self._arrow(name, z + np.array([0.0, 0.0, dz]), k * np.array([tw.vx_mps, tw.vy_mps, 0.0]))
            wz = command.base_twist.wz_radps
            self._arrow("yaw", np.array([0.45, 0.0, 0.35]), k * np.array([0.0, 0.45 * wz, 0.0]))
        else:
            for name in ("twist", "pedal", "intent", "yaw"):
                self._arrow(name, zero, zero)
        if pedal is not None and pedal.enabled and not pedal.stale:
            tau = np.asarray(pedal.resistance_nm, dtype=np.float64)
            self._arrow(
                "resistance",
                z + np.array([0.0, 0.0, 0.09]),
                self.cfg.torque_arrow_scale_m_per_nm * np.array([tau[0], tau[1], 0.0]),
            )
        else:
            self._arrow("resistance", zero, zero)
        for i, side in enumerate(self.sides):
            name = f"guide_{side}"
            if name not in self.arrows:
                continue
            hand = hands.get(side)
            if guidance is None or not guidance.enabled or guidance.stale or hand is None:
                self._arrow(name, zero, zero)
                continue
            # v_guide is in the robot base frame (the guidance channel rotates it there).
            v = np.asarray(guidance.v_guide, dtype=np.float64).reshape(-1, 3)[i]
            n = float(np.linalg.norm(v))
            self._arrow(name, hand.pos_m, self.cfg.guidance_arrow_m * v / n if n > 1e-9 else zero)
        self.updates["arrows"] += 1

    def update_hands(self, hands: dict[str, HandState]) -> None:
        for name, hand in hands.items():
            sphere = self.hands[name]
            sphere.position = hand.pos_m
            if not sphere.visible:
                sphere.visible = True
            text = f"{name} m̂ {hand.m_hat:.2f}" if hand.m_hat is not None else name
            if self._label_text.get(name) != text:
                self.hand_labels[name].text = text
                self._label_text[name] = text
            if hand.m_hat is not None:
                r, g, b = (int(c) for c in colour_m_hat(np.array([hand.m_hat]), self.colours)[0])
                if self._hand_colour.get(name) != (r, g, b):  # only a change costs a message
                    sphere.color = (r, g, b)
                    self._hand_colour[name] = (r, g, b)

    def set_field_mode(self, mode: str, hands: dict[str, HandState] | None = None) -> None:
        """Reachability view: "off", "volume" (every grid point) or "slice" (the layer at hand height)."""
        self.field_mode = mode
        for arm in self.arms:
            _, pts, vals, cloud = self.field_clouds[arm.name]
            if mode == "off" or pts.shape[0] == 0:
                cloud.visible = False
                continue
            if mode == "volume":
                cloud.points = pts.astype(np.float32)
                cloud.colors = colour_m_hat(vals, self.colours)
            else:
                hand = (hands or {}).get(arm.name)
                z_local = 0.0
                if hand is not None:
                    Tinv = np.linalg.inv(arm.T_base_armbase)
                    z_local = float((Tinv[:3, :3] @ hand.pos_m + Tinv[:3, 3])[2])
                sel = np.abs(pts[:, 2] - z_local) <= self.cfg.field_step_m / 2 + 1e-9
                if not sel.any():
                    cloud.visible = False
                    continue
                cloud.points = pts[sel].astype(np.float32)
                cloud.colors = colour_m_hat(vals[sel], self.colours)
            cloud.visible = True

    def field_slice_layer(self, hands: dict[str, HandState]) -> tuple[int, ...]:
        """Which grid layer each hand is in (the slice view is redrawn only when this changes)."""
        out = []
        for arm in self.arms:
            hand = hands.get(arm.name)
            if hand is None:
                out.append(0)
                continue
            Tinv = np.linalg.inv(arm.T_base_armbase)
            z_local = float((Tinv[:3, :3] @ hand.pos_m + Tinv[:3, 3])[2])
            out.append(round(z_local / self.cfg.field_step_m))
        return tuple(out)
