"""Board detection: a ChArUco board found with OpenCV's ArUco module, its pose by solvePnP.

The board is the fiducial of the calibration (:class:`BoardSpec`): a chessboard whose white
squares carry ArUco markers, so a partly hidden or cropped board still gives identified
corners (an arm passing in front of the head camera hides a few, not all). Corners are
refined to sub-pixel by the detector; the pose is IPPE (planar) followed by
Levenberg-Marquardt refinement on the reprojection error, with the camera's own
intrinsics (the RealSense colour profile on hardware, the MuJoCo camera's on simulation).

Each detection carries what the solver needs to weigh it: the reprojection RMS, the share
of the board's corners it found (its confidence), and the 6x6 information matrix of the
pose from the reprojection Jacobian (a board far away or seen edge-on counts for less).

OpenCV is imported on first use (``pip install 'tripilot-ff[calib]'``), so hosts that
never calibrate do not need it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..description import intrinsics_from_fovy
from ..errors import CalibrationError, ConfigError
from .solver import Observation

INSTALL_HINT = "pip install 'tripilot-ff[calib]' (opencv-python-headless)"


def import_cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise ConfigError(f"calibration needs OpenCV: {INSTALL_HINT}") from None
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise ConfigError(f"this OpenCV ({cv2.__version__}) has no cv2.aruco.CharucoDetector (4.7+): {INSTALL_HINT}")
    return cv2


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares across and down, square and marker side, ArUco dictionary."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_4X4_50"

    def validate(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError(f"board: needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ConfigError(f"board: marker side {self.marker_m} m must be below the square side {self.square_m} m")

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> Any:
        cv2 = import_cv2()
        d = getattr(cv2.aruco, self.dictionary, None)
        if d is None:
            raise ConfigError(f"board.dictionary: {self.dictionary!r} is not an OpenCV ArUco dictionary")
        dictionary = cv2.aruco.getPredefinedDictionary(d)
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    def image(self, px_per_square: int = 100) -> np.ndarray:
        """The board as a greyscale image with no margin (for printing or a simulation texture)."""
        w, h = self.squares_x * px_per_square, self.squares_y * px_per_square
        out: np.ndarray = self.cv_board().generateImage((w, h), marginSize=0, borderBits=1)
        return out


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one colour stream, with OpenCV distortion coefficients (zeros in simulation)."""

    width: int
    height: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def check_image(self, camera: str, image: np.ndarray) -> None:
        """Refuse intrinsics that belong to another image size (the usual slip: a profile at other resolution)."""
        h, w = image.shape[:2]
        if (w, h) != (self.width, self.height):
            raise CalibrationError(
                f"mismatched intrinsics: camera {camera}'s image is {w}x{h} but its intrinsics are for "
                f"{self.width}x{self.height}; read the intrinsics from the stream profile that produced the image"
            )
        if not (0.0 < self.cx_px < w and 0.0 < self.cy_px < h) or self.fx_px <= 0 or self.fy_px <= 0:
            raise CalibrationError(
                f"mismatched intrinsics: camera {camera}'s principal point ({self.cx_px:.1f}, {self.cy_px:.1f}) px "
                f"or focal length ({self.fx_px:.1f}, {self.fy_px:.1f}) px cannot belong to a {w}x{h} image"
            )


@dataclass(frozen=True)
class Detection:
    """One board pose seen by one camera."""

    camera: str
    T_cam_board: np.ndarray
    info: np.ndarray
    reproj_rms_px: float
    n_corners: int
    coverage: float
    corners_px: np.ndarray

    def observation(self, pose: int) -> Observation:
        return Observation(
            camera=self.camera,
            pose=pose,
            T_cam_board=self.T_cam_board,
            info=self.info,
            reproj_rms_px=self.reproj_rms_px,
            coverage=self.coverage,
            n_corners=self.n_corners,
        )


class BoardDetector:
    """Finds one ChArUco board in images; reusable across cameras (intrinsics come with each image)."""

    def __init__(self, board: BoardSpec, min_corners: int = 6, pixel_sigma_floor_px: float = 0.1) -> None:
        board.validate()
        self.spec = board
        self._cv2 = import_cv2()
        self._board = board.cv_board()
        cv2 = self._cv2
        params = cv2.aruco.DetectorParameters()
        charuco = cv2.aruco.CharucoParameters()
        charuco.tryRefineMarkers = True
        self._detector = cv2.aruco.CharucoDetector(self._board, charuco, params)
        self.min_corners = max(4, int(min_corners))
        self.sigma_floor = float(pixel_sigma_floor_px)

    def detect(self, camera: str, image: np.ndarray, intr: Intrinsics) -> Detection | None:
        """The board's pose in the camera frame (OpenCV axes), or None if too little of it is visible."""
        cv2 = self._cv2
        intr.check_image(camera, image)
        gray = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        obj, img = self._board.matchImagePoints(corners, ids)
        obj = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
        img = np.asarray(img, dtype=np.float64).reshape(-1, 2)
        K, dist = intr.matrix(), np.asarray(intr.dist, dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = proj.reshape(-1, 2) - img
        rms = float(np.sqrt(np.mean(np.sum(err * err, axis=1))))
        R, _ = cv2.Rodrigues(rvec)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, tvec.reshape(3)
        sigma = max(rms, self.sigma_floor)
        return Detection(
            camera=camera,
            T_cam_board=T,
            info=pose_information(T, obj, intr, sigma),
            reproj_rms_px=rms,
            n_corners=len(obj),
            coverage=len(obj) / self.spec.n_corners,
            corners_px=img,
        )


def pose_information(T_cam_board: np.ndarray, obj: np.ndarray, intr: Intrinsics, sigma_px: float) -> np.ndarray:
    """Information (J^T J / sigma^2) of a board pose under a right perturbation [v; w], from its corners.

    A board corner p moves to ``R (p + w x p + v) + t``; the pinhole projection's Jacobian turns
    that into pixels (distortion neglected: it changes the weights, not the estimate).
    """
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    pc = obj @ R.T + t
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    n = len(obj)
    du = np.zeros((n, 2, 3))
    du[:, 0, 0] = intr.fx_px / z
    du[:, 0, 2] = -intr.fx_px * x / (z * z)
    du[:, 1, 1] = intr.fy_px / z
    du[:, 1, 2] = -intr.fy_px * y / (z * z)
    skew = np.zeros((n, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -obj[:, 2], obj[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = obj[:, 2], -obj[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -obj[:, 1], obj[:, 0]
    dpc = np.concatenate([np.broadcast_to(R, (n, 3, 3)), -R @ skew], axis=2)  # (n, 3, 6)
    J = (du @ dpc).reshape(2 * n, 6)
    out: np.ndarray = J.T @ J / (sigma_px * sigma_px)
    return out


def intrinsics_for(fovy_deg: float, width: int, height: int) -> Intrinsics:
    """A MuJoCo camera's intrinsics (square pixels, centred principal point, no distortion)."""
    fx, fy, cx, cy = intrinsics_from_fovy(fovy_deg, width, height)
    return Intrinsics(width, height, fx, fy, cx, cy)
