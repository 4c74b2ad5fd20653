"""The certification mode is chosen once, when a shield is built (`dmps_jax.shield.certification`),
and passed down: the protocol's shields hold it, a shield asked for robust and continuous-time
certification at once is refused when it is built, and the descriptions say which mode runs
(the shields' behaviour under each mode: tests/test_shield_*.py, test_robust*.py,
test_continuous.py)."""
from __future__ import annotations

import pytest

from dmps_jax.shield.certification import (
    ContinuousTime, Robust, SampleTime, certification_of,
)
from dmps_jax.shield.planners.mcts import MCTSPlanner
from dmps_jax.shield.planners.shooting import ShootingPlanner
from dmps_jax.shield.protocol import DMPSShield, MPSShield, describe


def test_the_options_choose_one_certification():
    assert certification_of() == SampleTime()
    assert certification_of(continuous=True) == ContinuousTime()
    assert certification_of(disturbance=0.001) == Robust(0.001)
    with pytest.raises(ValueError, match="sample-time only"):
        certification_of(True, 0.001)
    assert MPSShield(disturbance=0.001).certification == Robust(0.001)
    assert DMPSShield(ShootingPlanner(), continuous=True).certification == ContinuousTime()
    with pytest.raises(ValueError, match="sample-time only"):
        MPSShield(continuous=True, disturbance=0.001)          # refused when built
    assert describe(MPSShield(disturbance=(0.0, 0.5))) == "mps (robust, disturbance [0, 0.5])"
    assert describe(MPSShield(continuous=True)) == "mps (continuous-time)"
    assert describe(MPSShield()) == "mps (sample-time)"


def test_the_planner_is_switched_to_the_certification_or_refused():
    assert ContinuousTime().planner(ShootingPlanner()).continuous
    assert Robust(0.001).planner(ShootingPlanner()) == ShootingPlanner()
    with pytest.raises(TypeError, match="no robust"):
        Robust(0.001).planner(MCTSPlanner())
