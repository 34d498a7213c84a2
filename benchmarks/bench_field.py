"""Station-side cue costs: m-hat value + gradient per query, and a force-reflection tick for two arms.

Baselines, measured in the same run:

* m-hat: the bare numpy forward pass of the same 3-64-64-1 network (two
  matrix-vector products and tanh, no gradient, no wrapper);
* reflection: the unavoidable part of a two-arm tick, the four Pinocchio
  gravity evaluations g(q_lead), g(q_fol) per arm, called directly.

Goals (medians; p99 is printed too, and on a shared two-core host it is set
by scheduling, not by this code): m-hat value + gradient <= 50 us per query; a
two-arm reflection tick well under 0.5 ms (the leader loop runs at >= 200 Hz). The
guidance tick for both arms (FK, manipulability, m-hat) is shown for scale.

    python benchmarks/bench_field.py [--n 20000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import row, verdict

from tripilot.shared.description import PIPER
from tripilot.shared.dynamics import ArmModel
from tripilot.shared.feedback.field import BatchKinematics, ManipulabilityField
from tripilot.shared.feedback.guidance import Guidance
from tripilot.shared.feedback.reflection import ForceReflection

FIELD_GOAL_US = 50.0
REFLECTION_GOAL_MS = 0.5


def timed(fn, inputs: list) -> np.ndarray:
    out = np.empty(len(inputs))
    for i, a in enumerate(inputs):
        t0 = time.perf_counter()
        fn(*a)
        out[i] = time.perf_counter() - t0
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    field = ManipulabilityField.load()
    qs = rng.uniform(PIPER.q_min_rad, PIPER.q_max_rad, size=(args.n, 6))
    xs, _ = BatchKinematics().tcp_and_manipulability(qs)
    mlp = field._mlp  # the same weights, for the bare baseline

    def bare_forward(x: np.ndarray) -> float:
        return float(mlp.w3 @ np.tanh(mlp.W2 @ np.tanh(mlp.W1x @ x + mlp.b1x) + mlp.b2))

    inputs = [(x,) for x in xs]
    for a in inputs[:200]:
        field.value_and_grad(*a)
    t_field = timed(field.value_and_grad, inputs) * 1e6
    t_bare = timed(bare_forward, inputs) * 1e6
    print("manipulability field m-hat (3-64-64-1 tanh, numpy)")
    print(row("value_and_grad", t_field, "us"))
    print(row("baseline: bare forward pass, no gradient", t_bare, "us"))
    p50 = float(np.median(t_field))
    print(f"  ratio to baseline: {p50 / float(np.median(t_bare)):.2f}x at p50")
    ok_field = p50 <= FIELD_GOAL_US
    print(f"  goal p50 <= {FIELD_GOAL_US:.0f} us: {verdict(ok_field)} (p99 {np.percentile(t_field, 99):.1f} us)")

    models = (ArmModel(), ArmModel())
    refl = (ForceReflection(models[0]), ForceReflection(models[1]))
    n = min(args.n, 10000)
    q_lead = qs[:n]
    q_fol = q_lead + rng.normal(0, 0.01, size=q_lead.shape)
    tau = np.stack([models[0].gravity(q) for q in q_fol]) + rng.normal(0, 0.3, size=q_fol.shape)

    def two_arm_tick(i: int) -> None:
        for arm in (0, 1):
            refl[arm].step(q_lead[i], tau[i], q_fol[i], 0.0, sample_id=i)

    def four_gravities(i: int) -> None:
        for arm in (0, 1):
            models[arm].gravity(q_lead[i])
            models[arm].gravity(q_fol[i])

    idx = [(i,) for i in range(n)]
    for a in idx[:200]:
        two_arm_tick(*a)
    t_refl = timed(two_arm_tick, idx) * 1e3
    t_grav = timed(four_gravities, idx) * 1e3
    print("force reflection, eq. (1), one leader tick for both arms")
    print(row("ForceReflection.step x 2", t_refl))
    print(row("baseline: 4 bare gravity evaluations", t_grav))
    p50r = float(np.median(t_refl))
    print(f"  ratio to baseline: {p50r / float(np.median(t_grav)):.1f}x at p50")
    ok_refl = p50r <= REFLECTION_GOAL_MS
    p99r = float(np.percentile(t_refl, 99))
    print(f"  goal p50 <= {REFLECTION_GOAL_MS} ms: {verdict(ok_refl)} (p99 {p99r:.3f} ms: scheduling on a shared host)")

    guidance = Guidance(ArmModel(), field)
    t_guid = timed(lambda i: guidance.step(qs[i], qs[-i - 1], 0.0), idx[:5000]) * 1e3
    print("reachability guidance, eq. (2), both arms (for scale)")
    print(row("Guidance.step", t_guid))
    return 0 if ok_field and ok_refl else 1


if __name__ == "__main__":
    raise SystemExit(main())
