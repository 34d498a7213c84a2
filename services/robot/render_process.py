"""MuJoCo camera rendering and image encoding in their own process, fed the model state through shared memory.

Why a process: rendering (Mesa's software rasteriser on a host without a GPU), the depth conversion and the
JPEG/zlib encoding run in Python threads that hold the GIL for much of their time. Beside a 200-500 Hz
physics and watchdog loop in the same interpreter, every frame set delayed control ticks. In a child process
they compete only for CPU, where the child runs at a lower priority (``render_nice``).

Protocol (the parent never waits on the child):

- state in: a shared-memory block holds ``t_sim``, ``t_mono_ns`` and ``qpos`` under a sequence lock. The
  physics loop writes the newest snapshot there (a copy of nq floats) and wakes the child with one byte on
  a pipe, only when the child has taken everything before it; a snapshot that replaces one not yet taken
  counts as dropped.
- frames out: the child sends each rendered, encoded frame set back as one msgpack message on a pipe (never
  pickle); the parent drains that pipe whenever the service polls for images.
- the child stops when the parent sets the stop flag, when its parent process goes away (no orphans), or
  on error, which it reports as a message (with its traceback) before it exits.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing import get_context, shared_memory
from multiprocessing.connection import Connection
from typing import Any

import msgspec
import numpy as np

from tripilot.shared.errors import DeviceError

from .backend import CameraImage

log = logging.getLogger(__name__)

# Header words (int64) of the shared state block.
_SEQLOCK, _PUBLISHED, _TAKEN, _STOP, _T_MONO = range(5)
_HDR_WORDS = 8


@dataclass(frozen=True)
class RenderSettings:
    """What the child needs to build its own model and renderer (plain values: it is started with spawn)."""

    xml: str
    cameras: tuple[str, ...]
    width: int
    height: int
    depth: bool
    jpeg_quality: int
    llvmpipe_threads: int
    nice: int  # absolute nice value of the render process (>= 0: never above the control loops)


class _Image(msgspec.Struct, frozen=True):
    camera: str
    stream: str
    pixels: bytes
    dtype: str
    shape: tuple[int, ...]
    encoding: str
    data: bytes
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_base_camera: list[float]


class _FrameSet(msgspec.Struct, tag="frames"):
    index: int
    t_sim_s: float
    t_mono_ns: int
    render_ms: float
    encode_ms: float
    images: list[_Image]


class _Ready(msgspec.Struct, tag="ready"):
    pid: int
    gl: str


class _Failed(msgspec.Struct, tag="failed"):
    error: str
    trace: str


_Msg = _FrameSet | _Ready | _Failed
_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(_Msg)


class RenderProcess:
    """The parent's handle on the render child: ``submit`` snapshots, ``take`` encoded images."""

    def __init__(self, settings: RenderSettings, nq: int) -> None:
        self.settings = settings
        self.nq = nq
        self.frames_rendered = 0
        self.frames_dropped = 0
        self.render_ms: deque[float] = deque(maxlen=256)
        self.encode_ms: deque[float] = deque(maxlen=256)
        self.error: str | None = None
        self._published = 0
        self._shm: shared_memory.SharedMemory | None = None
        self._proc: Any = None
        self._wake_w: Connection | None = None
        self._out_r: Connection | None = None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self, timeout_s: float = 60.0) -> None:
        """Spawn the child and wait until its GL context and model are ready (or its error)."""
        size = _HDR_WORDS * 8 + (1 + self.nq) * 8
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._hdr = np.ndarray((_HDR_WORDS,), dtype=np.int64, buffer=self._shm.buf, offset=0)
        self._state = np.ndarray((1 + self.nq,), dtype=np.float64, buffer=self._shm.buf, offset=_HDR_WORDS * 8)
        self._hdr[:] = 0
        ctx = get_context("spawn")  # never fork a process that runs Zenoh and GL threads
        wake_r, self._wake_w = ctx.Pipe(duplex=False)
        self._out_r, out_w = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_child_main,
            args=(self.settings, self._shm.name, self.nq, wake_r, out_w, os.getpid()),
            name="tripilot-render",
            daemon=True,
        )
        self._proc.start()
        wake_r.close()
        out_w.close()
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self.stop()
                raise DeviceError(f"camera render process did not start within {timeout_s:.0f} s")
            if self._out_r.poll(min(left, 0.2)):
                try:
                    msg = _decoder.decode(self._out_r.recv_bytes())
                except EOFError:
                    msg = None
                if isinstance(msg, _Ready):
                    log.info(
                        "mujoco render process (pid %d, %s): %d cameras at %dx%d, nice %d",
                        msg.pid,
                        msg.gl,
                        len(self.settings.cameras),
                        self.settings.width,
                        self.settings.height,
                        self.settings.nice,
                    )
                    return
                detail = msg.error if isinstance(msg, _Failed) else "it exited without a word"
                self.stop()
                raise DeviceError(
                    f"camera renderer failed to start: {detail}. Headless rendering needs EGL (MUJOCO_GL=egl, "
                    "Mesa) or OSMesa (MUJOCO_GL=osmesa); or set mujoco.cameras_enabled=false"
                )
            if not self._proc.is_alive():
                self.stop()
                raise DeviceError(f"camera render process exited with code {self._proc.exitcode} before it was ready")

    def submit(self, t_sim_s: float, t_mono_ns: int, qpos: np.ndarray) -> None:
        """Publish the newest state (physics thread). Copies nq floats; never blocks on the child."""
        if self._wake_w is None or self.error is not None:
            return
        hdr, st = self._hdr, self._state
        k = self._published + 1
        hdr[_SEQLOCK] += 1  # odd: writing
        st[0] = t_sim_s
        st[1:] = qpos
        hdr[_T_MONO] = t_mono_ns
        hdr[_PUBLISHED] = k
        hdr[_SEQLOCK] += 1  # even: consistent
        self._published = k
        taken = int(hdr[_TAKEN])
        if taken == k - 1:  # the child has everything before this one: it is (or will be) waiting for a wake
            with contextlib.suppress(OSError):  # the child is gone; take() reports it
                self._wake_w.send_bytes(b"w")
        elif taken < k - 1:
            self.frames_dropped += 1

    def take(self) -> list[CameraImage]:
        """Images of every frame set the child sent since the last call, oldest first (any one thread)."""
        out: list[CameraImage] = []
        r = self._out_r
        if r is None:
            return out
        try:
            while r.poll(0):
                msg = _decoder.decode(r.recv_bytes())
                if isinstance(msg, _FrameSet):
                    self._accept(msg, out)
                elif isinstance(msg, _Failed) and self.error is None:
                    self.error = msg.error
                    log.error("mujoco render process failed: %s\n%s", msg.error, msg.trace)
        except (EOFError, OSError):
            pass
        if self.error is None and self._proc is not None and not self._proc.is_alive():
            self.error = f"render process exited unexpectedly (code {self._proc.exitcode})"
            log.error("mujoco %s", self.error)
        return out

    def _accept(self, fs: _FrameSet, out: list[CameraImage]) -> None:
        self.frames_rendered += 1
        self.render_ms.append(fs.render_ms)
        self.encode_ms.append(fs.encode_ms)
        for im in fs.images:
            out.append(
                CameraImage(
                    camera=im.camera,
                    stream=im.stream,
                    t_mono_ns=fs.t_mono_ns,
                    pixels=np.frombuffer(im.pixels, dtype=im.dtype).reshape(im.shape),
                    fx_px=im.fx_px,
                    fy_px=im.fy_px,
                    cx_px=im.cx_px,
                    cy_px=im.cy_px,
                    T_base_camera=np.asarray(im.T_base_camera, dtype=np.float64).reshape(4, 4),
                    encoding=im.encoding,
                    data=im.data,
                )
            )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the child to stop, wait for it, kill it if it will not; release the shared memory."""
        proc = self._proc
        if self._shm is not None and proc is not None:
            self._hdr[_STOP] = 1
            if self._wake_w is not None:
                with contextlib.suppress(OSError):
                    self._wake_w.send_bytes(b"s")
        if proc is not None:
            deadline = time.monotonic() + timeout_s
            while proc.is_alive() and time.monotonic() < deadline:
                self._drain()  # a child blocked sending a frame set finishes it, then sees the flag
                proc.join(0.05)
            if proc.is_alive():
                log.warning(
                    "mujoco render process (pid %d) did not stop within %.0f s: killing it", proc.pid, timeout_s
                )
                proc.kill()
                proc.join(5.0)
            log.info(
                "mujoco render process: stopped (exit code %s) after %d frame sets, %d dropped",
                proc.exitcode,
                self.frames_rendered,
                self.frames_dropped,
            )
            self._proc = None
        for conn in (self._wake_w, self._out_r):
            if conn is not None:
                conn.close()
        self._wake_w = self._out_r = None
        if self._shm is not None:
            del self._hdr, self._state
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def _drain(self) -> None:
        r = self._out_r
        try:
            while r is not None and r.poll(0):
                r.recv_bytes()
        except (EOFError, OSError):
            pass


# --------------------------------------------------------------------------- the child


def _child_main(s: RenderSettings, shm_name: str, nq: int, wake: Connection, out: Connection, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent stops us
    try:
        # Absolute, not relative: the robot process may itself run at a negative nice value.
        os.setpriority(os.PRIO_PROCESS, 0, s.nice)
        # Read by Mesa when the first GL context of the process is made; a user's own setting wins.
        os.environ.setdefault("LP_NUM_THREADS", str(s.llvmpipe_threads))
        # Spawned children share the parent's resource tracker, so attaching adds nothing the parent's
        # unlink would not remove; a parent that dies without unlinking is cleaned up by that tracker.
        shm = shared_memory.SharedMemory(name=shm_name)
        r = _ChildRenderer(s)
    except BaseException as exc:
        out.send_bytes(_encoder.encode(_Failed(error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc())))
        return
    hdr = np.ndarray((_HDR_WORDS,), dtype=np.int64, buffer=shm.buf, offset=0)
    st = np.ndarray((1 + nq,), dtype=np.float64, buffer=shm.buf, offset=_HDR_WORDS * 8)
    qpos = np.empty(nq)
    out.send_bytes(_encoder.encode(_Ready(pid=os.getpid(), gl=os.environ.get("MUJOCO_GL", "egl"))))
    try:
        while not hdr[_STOP] and os.getppid() == parent:
            if wake.poll(0.2):
                while wake.poll(0):
                    wake.recv_bytes()
            k = int(hdr[_PUBLISHED])
            if k <= int(hdr[_TAKEN]) or hdr[_STOP]:
                continue
            while True:  # sequence lock: copy until the writer was not in the middle of a write
                s0 = int(hdr[_SEQLOCK])
                k = int(hdr[_PUBLISHED])
                t_sim = float(st[0])
                qpos[:] = st[1:]
                t_mono = int(hdr[_T_MONO])
                if s0 % 2 == 0 and int(hdr[_SEQLOCK]) == s0:
                    break
                time.sleep(0)
            hdr[_TAKEN] = k
            out.send_bytes(_encoder.encode(r.frame_set(k, t_sim, t_mono, qpos)))
    except (BrokenPipeError, EOFError):
        pass  # the parent went away
    except BaseException as exc:
        with contextlib.suppress(OSError):
            out.send_bytes(_encoder.encode(_Failed(error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc())))
    finally:
        r.free()
        del hdr, st
        shm.close()


class _ChildRenderer:
    """Owns the GL context, its own MjModel/MjData, and renders + encodes one frame set per snapshot."""

    def __init__(self, s: RenderSettings) -> None:
        import mujoco

        from tripilot.shared import description as desc

        self.s = s
        self.mj = mujoco
        self.desc = desc
        backend = os.environ.get("MUJOCO_GL", "egl").lower()
        if backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.egl import GLContext
        m = mujoco.MjModel.from_xml_string(s.xml)
        self.m = m
        self.ctx = GLContext(s.width, s.height)
        self.ctx.make_current()
        self.con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        extent = m.stat.extent
        near, far = m.vis.map.znear * extent, m.vis.map.zfar * extent
        # Reverse-Z depth buffer (mjDEPTH_ZEROFAR) to metric depth, as mujoco.Renderer does it.
        c = -(far + near) / (far - near)
        d = -(2.0 * far * near) / (far - near)
        self.zc, self.zd = -0.5 * c - 0.5, -0.5 * d
        self.cams = []
        for name in s.cameras:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = m.camera(name).id
            spec = desc.ROBOT.camera(name)
            self.cams.append((name, cam, spec, spec.intrinsics(s.width, s.height)))
        self.data = mujoco.MjData(m)
        self.scene = mujoco.MjvScene(m, maxgeom=2000)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.rect = mujoco.MjrRect(0, 0, s.width, s.height)
        self.rgb = np.empty((s.height, s.width, 3), dtype=np.uint8)
        self.depth = np.empty((s.height, s.width), dtype=np.float32)
        self.base_body = m.body("base").id

    def frame_set(self, index: int, t_sim: float, t_mono_ns: int, qpos: np.ndarray) -> _FrameSet:
        from .imaging import encode_pixels

        mujoco, desc, m, rd = self.mj, self.desc, self.m, self.data
        t0 = time.perf_counter()
        rd.qpos[:] = qpos
        mujoco.mj_kinematics(m, rd)
        mujoco.mj_camlight(m, rd)
        T_world_base = desc.make_T(rd.xmat[self.base_body].reshape(3, 3), rd.xpos[self.base_body])
        T_base_world = desc.inv_T(T_world_base)
        raw: list[tuple[str, str, np.ndarray, tuple[float, float, float, float], np.ndarray]] = []
        for name, cam, spec, intr in self.cams:
            mujoco.mjv_updateScene(m, rd, self.option, self.perturb, cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
            mujoco.mjr_render(self.rect, self.scene, self.con)
            mujoco.mjr_readPixels(self.rgb, self.depth if self.s.depth else None, self.rect, self.con)
            cid = cam.fixedcamid
            T = T_base_world @ desc.T_cv_from_mujoco_camera(rd.cam_xpos[cid], rd.cam_xmat[cid])
            raw.append((name, "color", np.flipud(self.rgb).copy(), intr, T))
            if self.s.depth:
                z = self.zd / (np.flipud(self.depth).astype(np.float64) + self.zc)
                valid = (z >= spec.depth_min_m) & (z <= spec.depth_max_m)
                mm = np.where(valid, np.rint(z * 1000.0), 0.0).astype(np.uint16)
                raw.append((name, "depth", mm, intr, T))
        t1 = time.perf_counter()
        images = []
        for name, stream, px, (fx, fy, cx, cy), T in raw:
            encoding, data = encode_pixels(stream, px, self.s.jpeg_quality)
            images.append(
                _Image(
                    camera=name,
                    stream=stream,
                    pixels=px.tobytes(),
                    dtype=px.dtype.str,
                    shape=px.shape,
                    encoding=encoding,
                    data=data,
                    fx_px=fx,
                    fy_px=fy,
                    cx_px=cx,
                    cy_px=cy,
                    T_base_camera=[float(v) for v in T.ravel()],
                )
            )
        t2 = time.perf_counter()
        return _FrameSet(
            index=index,
            t_sim_s=t_sim,
            t_mono_ns=t_mono_ns,
            render_ms=(t1 - t0) * 1e3,
            encode_ms=(t2 - t1) * 1e3,
            images=images,
        )

    def free(self) -> None:
        try:
            self.con.free()
            self.ctx.free()
        except Exception:
            pass
