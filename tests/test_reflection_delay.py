"""Force reflection into a stiff wall at 75 +- 15 ms each way and 3 % loss (services/reflection_delay.py).

The simulated hand pushes the right leader's joint 1 into a wall the MuJoCo follower presses against (its joint
saturates at 32 N m), holds, and lets go. With the passivity controller and the delay scheduling the leader
settles against the wall; without them the delayed loop bounces it off the wall again and again.
"""

from __future__ import annotations

import pytest

from tripilot.services.reflection_delay import WallRunConfig, off, run_wall

pytestmark = pytest.mark.slow

CFG = WallRunConfig(delay_ms=75.0, jitter_ms=15.0, loss=0.03, seed=4)


@pytest.fixture(scope="module")
def runs():
    return run_wall(CFG), run_wall(off(CFG))


def test_with_passivity_the_leader_settles_against_the_wall_and_the_energy_balance_holds(runs) -> None:
    on, _ = runs
    f = on.figures
    assert on.t_contact_s is not None, "the follower never reached the wall"
    assert f["held_p2p_rad"] < 0.005, f  # from 3 s after contact until the hand lets go
    assert f["w_min_j"] > -0.05, f  # what the network generated and pushed into the hand, J
    assert f["after_release_ring_rad"] < 0.005, f
    assert f["damping_max_nms"] > 0.0, f  # the controller did act: the delay alone is not what settled it


def test_without_passivity_the_same_run_bounces_off_the_wall(runs) -> None:
    _, bare = runs
    f = bare.figures
    assert bare.t_contact_s is not None
    assert f["held_p2p_rad"] > 0.05, f  # the negative control: the test is hard enough to fail
    assert f["w_min_j"] < -1.0, f  # the delayed loop generated joules of energy
