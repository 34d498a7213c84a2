"""Simulation real-time factor (RTF), with and without cameras, and the station's dynamics calls.

Sections, each against a baseline measured in the same run:

1. **No cameras**, free-running ``step_n`` in 100 ms chunks of simulation time, per scene.
   Baseline: bare ``mujoco.mj_step`` on the same model and state (what the backend adds:
   base servo, contacts, lidar sweep). Goal: RTF >= 10.
2. **Three 320x240 colour + depth cameras at 30 Hz**, paced like the robot service
   (``step(now)`` at 500 Hz on the wall clock): per-chunk RTF (the simulation must keep
   up: RTF >= 1 at p50, with no lag events), camera frame sets per second, and a
   free-running ``step_n`` RTF while the render thread is saturated (the headroom).
   Baseline: the same paced loop with cameras off.
3. **Dynamics** (``ArmModel``): gravity and manipulability per call, against the bare
   Pinocchio call they wrap. Goal: tens of microseconds at most.

Per-chunk RTF is reported as p50 and as its slow tail ("p99" = the chunk at the 99th
percentile of wall time, i.e. the 1st percentile of RTF).

    python benchmarks/bench_sim.py [--chunks 200] [--paced-s 6] [--scenes empty room corridor]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import pct, row, verdict

from tripilot.services.robot.backend import ArmTargets
from tripilot.services.robot.mujoco_backend import MujocoBackend, MujocoBackendConfig
from tripilot.shared import description as desc
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.messages import Twist2D

GOAL_RTF_NO_CAMERAS = 10.0
GOAL_RTF_CAMERAS = 1.0
CHUNK_STEPS = 100  # 100 ms of simulation per chunk


def hold_ready(b: MujocoBackend) -> None:
    q = np.concatenate([desc.PIPER.q_ready_rad, desc.PIPER.q_ready_rad])
    b.write_arms(
        ArmTargets(
            q_rad=q,
            dq_radps=np.zeros(12),
            kp=np.full(12, 7.0),
            kd=np.full(12, 0.8),
            tau_ff_nm=np.zeros(12),
            gripper_m=np.full(2, 0.04),
        )
    )


def rtf_summary(rtf: list[float]) -> tuple[float, float]:
    """(p50, slow tail): the 50th and the 1st percentile of per-chunk RTF."""
    p50, p1 = pct(rtf, 50, 1)
    return p50, p1


def bench_no_cameras(scene: str, chunks: int) -> float:
    b = MujocoBackend(MujocoBackendConfig(scene=scene, cameras_enabled=False))
    b.connect()
    hold_ready(b)
    b.write_base(Twist2D(vx_mps=0.05, wz_radps=0.1))  # a slowly moving base: contacts and lidar stay realistic
    b.step_n(500)
    dt = b.cfg.physics_dt_s
    m, d = b._model, b._data  # the same model and state, for the bare-physics baseline
    assert m is not None and d is not None
    bare = mujoco.MjData(m)
    bare.qpos[:], bare.qvel[:], bare.ctrl[:] = d.qpos, d.qvel, d.ctrl
    rtf, rtf_bare = [], []
    for _ in range(chunks):
        t0 = time.perf_counter()
        b.step_n(CHUNK_STEPS)
        t1 = time.perf_counter()
        mujoco.mj_step(m, bare, CHUNK_STEPS)
        t2 = time.perf_counter()
        rtf.append(CHUNK_STEPS * dt / (t1 - t0))
        rtf_bare.append(CHUNK_STEPS * dt / (t2 - t1))
    p50, tail = rtf_summary(rtf)
    b50, btail = rtf_summary(rtf_bare)
    print(
        f"  {scene:<9s} backend RTF p50 {p50:6.1f}  p99-slow {tail:6.1f}   bare mj_step RTF p50 {b50:6.1f}  "
        f"p99-slow {btail:6.1f}   backend/bare {p50 / b50:4.2f}   goal p50 >= {GOAL_RTF_NO_CAMERAS:.0f}: "
        f"{verdict(p50 >= GOAL_RTF_NO_CAMERAS)} (slow tail {verdict(tail >= GOAL_RTF_NO_CAMERAS)})"
    )
    b.close()
    return p50


def paced(scene: str, seconds: float, cameras: bool) -> dict[str, float | list[float]]:
    """Step like the robot service: step(now) at 500 Hz on the monotonic clock; drain images like its camera loop."""
    cfg = MujocoBackendConfig(scene=scene, cameras_enabled=cameras)
    b = MujocoBackend(cfg)
    b.connect()
    hold_ready(b)
    b.write_base(Twist2D(vx_mps=0.05, wz_radps=0.1))
    period = 0.002
    t0 = time.monotonic()
    b.step(t0)
    k = 0
    chunk_t, chunk_sim = t0, b.sim_time_s
    rtf: list[float] = []
    step_ms: list[float] = []
    images = 0
    while True:
        k += 1
        target = t0 + k * period
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        if now - t0 > seconds:
            break
        a = time.perf_counter()
        b.step(now)
        step_ms.append((time.perf_counter() - a) * 1e3)
        if k % 16 == 0:  # the service's camera loop runs in its own thread at 30 Hz; polling here is equivalent
            images += len(b.poll_images())
        if now - chunk_t >= 0.1:
            rtf.append((b.sim_time_s - chunk_sim) / (now - chunk_t))
            chunk_t, chunk_sim = now, b.sim_time_s
    wall = time.monotonic() - t0
    out: dict[str, float | list[float]] = {
        "rtf": rtf,
        "step_ms": step_ms,
        "lag_events": float(b.sim_lag_events),
        "frame_sets_per_s": b.frames_rendered / wall,
        "dropped": float(b.frames_dropped),
        "images": float(images),
        "render_ms": list(b._renderer.render_ms) if b._renderer is not None else [0.0],
    }
    if cameras:
        # Headroom: free-running physics while the render thread is saturated.
        free = []
        for _ in range(20):
            a = time.perf_counter()
            b.step_n(CHUNK_STEPS)
            free.append(CHUNK_STEPS * cfg.physics_dt_s / (time.perf_counter() - a))
        out["free_rtf"] = free
    b.close()
    return out


def bench_cameras(scene: str, seconds: float) -> None:
    base = paced(scene, seconds, cameras=False)
    cam = paced(scene, seconds, cameras=True)
    for label, r in (("cameras off (baseline)", base), ("3 cameras 320x240 colour+depth @ 30 Hz", cam)):
        p50, tail = rtf_summary(r["rtf"])  # type: ignore[arg-type]
        print(f"  {scene} paced, {label}: RTF p50 {p50:5.3f}  p99-slow {tail:5.3f}, lag events {r['lag_events']:.0f}")
        print(row("    step(now) call", r["step_ms"]))  # type: ignore[arg-type]
    print(row("    render one frame set (3 cameras)", cam["render_ms"]))  # type: ignore[arg-type]
    fps = float(cam["frame_sets_per_s"])  # type: ignore[arg-type]
    print(
        f"    camera frame sets: {fps:.1f} /s (target 30), {cam['dropped']:.0f} snapshots superseded, "
        f"{cam['images']:.0f} images delivered"
    )
    free50, free_tail = rtf_summary(cam["free_rtf"])  # type: ignore[arg-type]
    print(f"    free-running RTF while rendering: p50 {free50:.1f}  p99-slow {free_tail:.1f}")
    p50, _ = rtf_summary(cam["rtf"])  # type: ignore[arg-type]
    ok = p50 >= 0.99 * GOAL_RTF_CAMERAS and cam["lag_events"] == 0 and free50 >= GOAL_RTF_CAMERAS
    print(f"  goal RTF >= 1 with cameras: {verdict(ok)}; camera rate {fps:.1f}/30 Hz: {verdict(fps >= 28.5)}")


def bench_dynamics(n: int) -> None:
    arm = ArmModel()
    rng = np.random.default_rng(0)
    qs = rng.uniform(desc.PIPER.q_min_rad, desc.PIPER.q_max_rad, (n, 6))
    model, data = arm.model, arm.data
    tcp = model.getFrameId("tcp")
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def timed(fn: object) -> list[float]:
        out = []
        for q in qs:
            a = time.perf_counter()
            fn(q)  # type: ignore[operator]
            out.append((time.perf_counter() - a) * 1e6)
        return out

    g = timed(arm.gravity)
    g_bare = timed(lambda q: pin.computeGeneralizedGravity(model, data, q))
    mt = timed(arm.manipulability)
    j_bare = timed(lambda q: pin.computeFrameJacobian(model, data, q, tcp, lwa))
    print(row("ArmModel.gravity", g, "us"))
    print(row("baseline: pin.computeGeneralizedGravity", g_bare, "us"))
    print(row("ArmModel.manipulability (translational)", mt, "us"))
    print(row("baseline: pin.computeFrameJacobian", j_bare, "us"))
    worst = max(pct(g, 99)[0], pct(mt, 99)[0])
    print(
        f"  overhead vs bare Pinocchio at p50: gravity {np.median(g) / np.median(g_bare):.1f}x, "
        f"manipulability {np.median(mt) / np.median(j_bare):.1f}x; goal p99 < 50 us: {verdict(worst < 50)}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chunks", type=int, default=200, help="100 ms chunks per scene without cameras")
    ap.add_argument("--paced-s", type=float, default=6.0, help="seconds of paced stepping, each with/without cameras")
    ap.add_argument("--scenes", nargs="+", default=sorted(desc.SCENES))
    ap.add_argument("--camera-scene", default="room")
    ap.add_argument("--dynamics-calls", type=int, default=20000)
    args = ap.parse_args()
    load = os.getloadavg()
    print(
        f"bench_sim: {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, mujoco {mujoco.__version__}"
    )
    print(f"1. no cameras: free-running step_n, {args.chunks} chunks of {CHUNK_STEPS} ms per scene")
    for scene in args.scenes:
        bench_no_cameras(scene, args.chunks)
    print(f"2. cameras, {args.camera_scene} scene, paced at 500 Hz for {args.paced_s:.0f} s each")
    bench_cameras(args.camera_scene, args.paced_s)
    print(f"3. dynamics, {args.dynamics_calls} random configurations")
    bench_dynamics(args.dynamics_calls)


if __name__ == "__main__":
    main()
