"""The MuJoCo render process: frames out of the control process, clean shutdown, no orphans, clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import wait_for
from tripilot.services.robot.imaging import decode_pixels
from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
from tripilot.services.robot.render_process import RenderProcess, RenderSettings
from tripilot.services.robot.service import encode_image
from tripilot.shared import description as desc
from tripilot.shared import messages as m
from tripilot.shared.errors import DeviceError

pytestmark = pytest.mark.skipif(os.environ.get("MUJOCO_GL", "egl") not in ("egl", "osmesa"), reason="needs EGL")


def _backend(**kw: object) -> MujocoBackend:
    b = MujocoBackend(MujocoBackendConfig(scene="room", cameras_enabled=True, **kw), jpeg_quality=90)  # type: ignore[arg-type]
    b.connect()
    return b


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone for our purposes (its parent has not reaped it yet).
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _images(b: MujocoBackend, timeout_s: float = 60.0) -> dict[tuple[str, str], object]:
    got: dict[tuple[str, str], object] = {}

    def complete() -> bool:
        b.step(time.monotonic())  # on the wall clock, as the service steps it
        for img in b.poll_images():
            got[(img.camera, img.stream)] = img
        return len(got) == 2 * len(b.camera_names)

    wait_for(complete, timeout_s, f"a colour and a depth image of every camera (got {sorted(got)})", interval=0.02)
    return got


def test_frames_come_encoded_from_another_process_with_the_rendered_state_time() -> None:
    b = _backend()
    try:
        pid = b._renderer.pid if b._renderer is not None else None
        assert pid is not None and pid != os.getpid() and _alive(pid)
        t_before = time.monotonic_ns()
        b.step(time.monotonic())  # the clock's origin
        images = _images(b)
        t_polled = time.monotonic_ns()
        W, H = b.cfg.camera_width, b.cfg.camera_height
        for name in desc.CAMERA_NAMES:
            color, depth = images[(name, "color")], images[(name, "depth")]
            assert color.encoding == "jpeg" and color.data[:2] == b"\xff\xd8"  # type: ignore[attr-defined]
            assert depth.encoding == "zlib-u16-mm"  # type: ignore[attr-defined]
            # Depth is lossless: the encoded bytes decode to exactly the pixels that came with them.
            np.testing.assert_array_equal(decode_pixels("zlib-u16-mm", depth.data, W, H), depth.pixels)  # type: ignore[attr-defined]
            jpeg = decode_pixels("jpeg", color.data, W, H).astype(float)  # type: ignore[attr-defined]
            assert jpeg.shape == (H, W, 3) and np.abs(jpeg - color.pixels).mean() < 6.0  # type: ignore[attr-defined]
            assert color.t_mono_ns == depth.t_mono_ns  # type: ignore[attr-defined]
        # The capture time is that of the rendered state (its simulation time on this host's monotonic clock),
        # not the time it was polled: a colour and a depth image of one frame set share it.
        t = images[("head", "color")].t_mono_ns  # type: ignore[attr-defined]
        assert t_before <= t <= t_polled
        # The robot service publishes the encoded bytes as they came (no second encode in this process).
        frame = encode_image(m.Stamper("test")(), images[("head", "color")], 10)
        assert frame.data == images[("head", "color")].data  # type: ignore[attr-defined]
        assert b.stats()["frames_rendered"] >= 1
    finally:
        b.close()
    assert b._renderer is None


def test_close_stops_the_child_and_frees_its_shared_memory() -> None:
    b = _backend()
    r = b._renderer
    assert r is not None and r.pid is not None and r._shm is not None
    pid, shm = r.pid, Path("/dev/shm") / r._shm.name.lstrip("/")
    assert shm.exists()
    _images(b)
    b.close()
    assert not _alive(pid), "the render process outlived close()"
    assert not shm.exists(), "the shared state block was left behind"


def test_a_render_process_that_dies_is_a_backend_fault() -> None:
    b = _backend()
    try:
        assert b._renderer is not None and b._renderer.pid is not None
        os.kill(b._renderer.pid, signal.SIGKILL)

        def faulted() -> bool:
            b.step_n(34)
            b.poll_images()
            return "camera_render_failed" in b.read().faults

        wait_for(faulted, 30.0, "the camera_render_failed fault after the render process was killed")
        assert "exited unexpectedly" in (b._renderer.error or "")
    finally:
        b.close()


def test_a_renderer_that_cannot_start_says_why() -> None:
    xml = desc.robot_mjcf("empty", camera_width=64, camera_height=48)
    r = RenderProcess(RenderSettings(xml, ("no_such_camera",), 64, 48, True, 80, 0, 0), nq=1)
    with pytest.raises(DeviceError, match=r"camera renderer failed to start: .*no_such_camera"):
        r.start(timeout_s=60.0)
    assert r._proc is None and r._shm is None


def test_the_render_process_does_not_outlive_a_killed_parent(tmp_path: Path) -> None:
    """A robot process killed outright (SIGKILL, no cleanup) leaves no render process behind."""
    script = textwrap.dedent(
        """
        import os, sys
        from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
        b = MujocoBackend(MujocoBackendConfig(scene="empty", cameras_enabled=True, camera_width=64, camera_height=48))
        b.connect()
        print(b._renderer.pid, flush=True)
        os.kill(os.getpid(), 9)
        """
    )
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180, env=env)
    assert out.returncode == -signal.SIGKILL, out.stderr[-2000:]
    child = int(out.stdout.strip().splitlines()[-1])
    deadline = time.monotonic() + 30.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(child), "the render process was orphaned when its parent was killed"
