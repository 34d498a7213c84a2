"""The reflection channel's time-domain passivity: port ledgers, observer, controller, round trip, scheduling."""

from __future__ import annotations

import numpy as np
import pytest

from tripilot.shared.feedback.passivity import (
    FollowerPort,
    LeaderPassivity,
    PassivityConfig,
    PortLedger,
    RoundTrip,
    delay_scheduled,
)


class _NoGravity:
    def gravity(self, q: np.ndarray) -> np.ndarray:
        return np.zeros(6)


class _ConstGravity:
    def gravity(self, q: np.ndarray) -> np.ndarray:
        return np.full(6, 2.0)


def test_a_port_ledger_splits_work_into_cumulative_input_and_output() -> None:
    g = PortLedger(2)
    g.add(np.array([0.5, -0.2]))
    g.add(np.array([-0.1, -0.3]))
    assert g.e_in_j == pytest.approx([0.5, 0.0])
    assert g.e_out_j == pytest.approx([0.1, 0.5])


def test_the_follower_port_counts_a_contact_pushed_back_as_input_and_driven_in_as_output() -> None:
    port = FollowerPort([_ConstGravity(), _ConstGravity()])
    q = np.zeros(12)
    tau = np.full(12, 2.0)
    tau[0] = 7.0  # joint 1 pushes on a wall with 5 N m beyond its gravity of 2
    port.step(np.zeros(12), q, tau)
    into_wall = np.zeros(12)
    into_wall[0] = 0.01
    port.step(into_wall, q, tau)  # the target is driven 0.01 rad further into the wall
    assert port.ledger.e_out_j[0] == pytest.approx(0.05) and port.ledger.e_in_j[0] == 0.0
    port.step(np.zeros(12), q, tau)  # the wall pushes the target back
    assert port.ledger.e_in_j[0] == pytest.approx(0.05)
    assert np.all(port.ledger.e_in_j[1:] == 0.0) and np.all(port.ledger.e_out_j[1:] == 0.0)  # gravity is no contact
    port.step_idle(np.ones(12))  # a hold moves the target without tracking it: nothing is booked
    port.step(np.ones(12), q, tau)
    assert port.ledger.e_in_j[0] == pytest.approx(0.05)


def _push(pc: LeaderPassivity, tau_net: float, v: float, ticks: int, dt: float = 0.004) -> list:
    """The leader moving at ``v`` on joint 1 while the network renders ``tau_net`` on it."""
    outs, q = [], 0.0
    for _ in range(ticks):
        dq = np.array([v, 0, 0, 0, 0, 0])
        out = pc.step(np.array([q, 0, 0, 0, 0, 0]), dq, np.array([tau_net, 0, 0, 0, 0, 0]), dt)
        q += v * dt
        outs.append(out)
    return outs


def test_with_no_energy_from_the_follower_the_controller_damps_what_the_network_would_push_into_the_hand() -> None:
    pc = LeaderPassivity(PassivityConfig(damping_max_nms=(50.0,) * 6))
    pc.remote(np.zeros(6), np.ones(6))  # the follower reports: nothing came back from the environment
    outs = _push(pc, tau_net=2.0, v=0.5, ticks=200)  # the network pushes along the motion: it would output 4 W
    assert all(o.damping_nms[0] > 0.0 for o in outs[1:])
    # The damping cancels the push: nothing reaches the hand, so the balance never goes meaningfully negative.
    assert outs[-1].tau_pc_nm[0] == pytest.approx(-2.0, abs=1e-6)
    assert min(o.w_j[0] for o in outs) > -1e-6
    assert pc.ledger.e_out_j[0] < 1e-6


def test_the_controller_stays_out_of_the_way_while_the_environment_gave_the_energy_back() -> None:
    pc = LeaderPassivity()
    pc.remote(np.zeros(6), np.ones(6))
    pc.remote(np.full(6, 10.0), np.ones(6))  # 10 J came back from the follower's side
    outs = _push(pc, tau_net=2.0, v=0.5, ticks=100)  # 0.4 s at 1 W: 0.4 J out
    assert all(o.damping_nms[0] == 0.0 and o.tau_pc_nm[0] == 0.0 for o in outs)
    assert outs[-1].w_j[0] == pytest.approx(10.0 - 2.0 * 0.5 * 0.004 * 99, rel=1e-6)


def test_a_torque_against_the_motion_needs_no_damping_and_the_cap_bounds_the_damping() -> None:
    pc = LeaderPassivity(PassivityConfig(damping_max_nms=(1.0,) * 6))
    pc.remote(np.zeros(6), np.ones(6))
    resisting = _push(pc, tau_net=-2.0, v=0.5, ticks=50)  # the operator pushes into the reflected wall
    assert all(o.damping_nms[0] == 0.0 for o in resisting)
    assert pc.ledger.e_in_j[0] > 0.0
    capped = LeaderPassivity(PassivityConfig(damping_max_nms=(1.0,) * 6))
    capped.remote(np.zeros(6), np.ones(6))
    outs = _push(capped, tau_net=20.0, v=0.5, ticks=50)
    assert max(o.damping_nms[0] for o in outs) == pytest.approx(1.0)
    assert min(o.w_j[0] for o in outs) < 0.0  # what the cap could not dissipate shows in the observer


def test_the_follower_energy_is_cumulative_so_lost_and_reordered_states_cost_nothing() -> None:
    stream = np.cumsum(np.abs(np.random.default_rng(3).normal(0.0, 0.1, (40, 6))), axis=0)
    every = LeaderPassivity()
    for e in stream:
        every.remote(e, np.ones(6))
    lossy = LeaderPassivity()
    kept = [e for i, e in enumerate(stream) if i % 3 != 1]  # a third lost
    kept[5], kept[6] = kept[6], kept[5]  # two reordered
    for e in kept:
        lossy.remote(e, np.ones(6))
    assert lossy.w_j() == pytest.approx(every.w_j())
    assert every.w_j() == pytest.approx(stream[-1] - stream[0])


def test_energy_credited_at_the_scale_of_its_arrival() -> None:
    pc = LeaderPassivity()
    pc.remote(np.zeros(6), np.ones(6))
    pc.remote(np.full(6, 1.0), np.full(6, 0.5))
    pc.remote(np.full(6, 2.0), np.full(6, 0.25))  # the scale fell (a longer link): the past is not rewritten
    assert pc.w_j() == pytest.approx(np.full(6, 0.75))


def test_the_round_trip_is_the_median_echo_and_ignores_foreign_sequence_numbers() -> None:
    rt = RoundTrip(window=8, step_ms=5.0)
    assert rt.rtt_s is None
    t0 = 1_000_000_000
    for seq in range(10):
        rt.sent(seq, t0 + seq * 10_000_000)
    for seq, delay_ms in zip(range(10), (150, 152, 148, 300, 151, 149, 150, 153, 147, 150), strict=True):
        rt.echo(seq, t0 + seq * 10_000_000 + delay_ms * 1_000_000)
    assert rt.rtt_s == pytest.approx(0.150)  # the 300 ms outlier does not move the median
    rt.echo(9, t0 + 10 * 10_000_000)  # the same echo again (the robot's next state): not a new sample
    rt.echo(99_999, t0)  # a command this station never sent
    assert rt.rtt_s == pytest.approx(0.150)


def test_delay_scheduling_softens_the_scale_and_adds_leader_damping() -> None:
    cfg = PassivityConfig(gain_rtt_ms=150.0, kd_per_rtt_s=(1.0,) * 6)
    s, kd = np.full(6, 0.6), np.full(6, 0.1)
    s_none, kd_none = delay_scheduled(s, kd, None, cfg)
    assert s_none is s and kd_none is kd
    s2, kd2 = delay_scheduled(s, kd, 0.150, cfg)
    assert s2 == pytest.approx(np.full(6, 0.3)) and kd2 == pytest.approx(np.full(6, 0.25))
