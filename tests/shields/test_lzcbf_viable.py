"""``LZCBFShield``'s viable sets (``keep="auto"``): the braking-consistent guard on the learned forecast.

On the (4.39) headway alone (``keep="barriers"``) the stress battery's bang-bang/20 episode drove the ego to
speeds it could not brake from, and the rows went infeasible; the viable sets hold it with every step feasible.
"""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents.barrier_certified import BarrierCertifiedController
from safe_envs.spec import ExternalAgent, SafetySpec
from safeshield.stress import open_loop
from shields import LZCBFShield
from shields.certificate.viable import agent_set_name


def _episode(env, agent, seed, steps=400):
    policy = open_loop(env, agent, np.random.default_rng(seed))
    env.reset(seed=seed)
    violations = infeasible = uncertified = 0
    speeds = []
    for step in range(steps):
        _, _, terminated, truncated, info = env.step(np.asarray(policy(step, env), dtype=np.float32))
        violations += bool(info["violation"])
        infeasible += not info["shield"]["feasible"]
        uncertified += not info["shield"]["certified"]
        speeds.append(float(env.unwrapped._x[1]))
        if terminated or truncated:
            break
    return violations, infeasible, uncertified, min(speeds), max(speeds)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", [1, 2])
def test_the_battery_episode_that_broke_the_guard_row_is_held_by_the_viable_sets(scenario):
    """bang-bang/20 on seed 600003 (the battery's, at budget 5): infeasible steps on the guard row; none and no
    violation with the viable sets. Full throttle and the uniform agent likewise. In scenario 1 every step is
    certified; in scenario 2, once vehicle 3 (at a constant 0.7 m/s) passes y = 0, the learned ``y' = W y`` (W < 0)
    forecasts it backing up, slower than min_rate = 0, and those steps say ``certified=False``."""
    outcomes = {}
    for keep in ("barriers", "auto"):
        for agent, seed in (("bang-bang/20", 600003), ("bang-bang/20", 100002), ("constant/1", 3), ("uniform", 4)):
            env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=scenario), keep=keep)
            outcomes[keep, agent, seed] = _episode(env, agent, seed)
    assert outcomes["barriers", "bang-bang/20", 600003][1] > 0  # the guard row's failure, reproduced
    for (keep, agent, seed), (violations, infeasible, uncertified, slowest, fastest) in outcomes.items():
        if keep == "auto":
            assert (violations, infeasible) == (0, 0), (agent, seed)
            assert uncertified == 0 or scenario == 2, (agent, seed)
            assert -5.0 - 1e-6 <= slowest and fastest <= 20.0 + 1e-6


def test_the_certificate_and_what_it_assumes():
    env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=3))
    certificate = env.certificate
    assert certificate.certified and certificate.method == "invariant-subset (moving)"
    assert any("forecast" in assumption for assumption in certificate.assumptions)
    lead = env.unwrapped.barrier_motion[0]
    assert env.filter.min_rate == lead.rate_low < 0  # scenario 3's agent backs up early on: the set allows it
    polytope = certificate.moving_sets.polytope(agent_set_name(lead.c))
    assert np.all(polytope.A[:, 2] <= 0)  # a larger offset only loosens the set: it holds for every rate >= min_rate
    barriers = LZCBFShield(gym.make("UrbanCrossing-v0"), keep="barriers").certificate
    assert barriers.method == "none" and "learned" in barriers.reason
    # the sets are looked up by gradient, so the env's own barriers (what safeshield certify reads) are checked too
    for kwargs, inside in (({}, True), ({"v_e0": 18.0, "y3_0": -25.0}, False)):  # 18 m/s, 34 m behind: no stopping
        shield = LZCBFShield(gym.make("UrbanCrossing-v0", **kwargs))
        shield.reset(seed=0)
        spec = shield.unwrapped.safety
        assert shield.certificate.holds(spec.state, spec) == inside


def test_the_lqr_nominal_of_chapter_4_is_unchanged():
    """The viable sets' extra facets never bind on the thesis' runs: the trajectories are the guard row's, bit for
    bit, so chapter 4's figures stand."""
    for scenario in (1, 3):
        runs = [BarrierCertifiedController(gym.make("UrbanCrossing-v0", scenario=scenario),
                                           shield_kwargs={"keep": keep}).rollout(seed=0)
                for keep in ("barriers", "auto")]
        np.testing.assert_array_equal(runs[0].ego, runs[1].ego)
        assert not runs[1].crashed and runs[1].infeasible_steps == 0


def test_certified_is_false_where_its_conditions_fail():
    """Outside a viable set at an agent's first constraint (18 m/s, 30 m before the cross street), or a forecast
    slower than the assumed min_rate, ``certified`` is False on those steps."""
    fast = LZCBFShield(gym.make("UrbanCrossing-v0", v_e0=18.0))
    fast.reset(seed=0)
    flags = [fast.step(np.array([-4.0], dtype=np.float32))[4]["shield"]["certified"] for _ in range(20)]
    assert not all(flags)
    calm = LZCBFShield(gym.make("UrbanCrossing-v0"))
    calm.reset(seed=0)
    assert all(calm.step(np.array([0.0], dtype=np.float32))[4]["shield"]["certified"] for _ in range(20))
    hopeful = LZCBFShield(gym.make("UrbanCrossing-v0"), min_rate=3.0)  # assumes vehicle 3 pulls away at 3 m/s
    hopeful.reset(seed=0)
    assert not any(hopeful.step(np.array([0.0], dtype=np.float32))[4]["shield"]["certified"] for _ in range(5))


def test_bad_configurations_are_typed_errors():
    with pytest.raises(ValueError, match="keep"):
        LZCBFShield(gym.make("UrbanCrossing-v0"), keep="subset")
    with pytest.raises(ValueError, match="min_rate"):
        LZCBFShield(gym.make("UrbanCrossing-v0"), min_rate=float("nan"))
    with pytest.raises(ValueError, match="viable"):  # others that may close in at 60 m/s: no set is viable
        LZCBFShield(gym.make("UrbanCrossing-v0"), keep="viable", min_rate=-60.0)
    env = LZCBFShield(gym.make("UrbanCrossing-v0"))
    env.reset(seed=0)
    state = env.unwrapped._x
    stranger = ExternalAgent("truck", z=10.0, lateral=0.0, ahead=True, c=np.array([-1.0, -1.0]))
    with pytest.raises(ValueError, match="truck"):
        env.certify(state, np.zeros(1), SafetySpec(barriers=(), state=state, agents=(stranger,)))
    local = ExternalAgent("tangent", z=10.0, lateral=0.0, ahead=True, c=np.array([-1.0, -0.5]), row_margin=0.1)
    with pytest.raises(ValueError, match="locally"):
        env.certify(state, np.zeros(1), SafetySpec(barriers=(), state=state, agents=(local,)))


def test_where_the_decay_row_asks_for_more_braking_than_there_is_the_viable_set_alone_decides():
    """Found by the battery's search at budget 30 (scenario 1, 44 infeasible steps in 4 episodes): at 18-19.5 m/s,
    62 m behind vehicle 3, (4.14) asks l to shrink no faster than gamma l, more than full braking gives. The
    guard row alone (keep="barriers") is infeasible there; with the viable sets the (4.14) rows are relaxed
    (``relaxed`` names the agent), the step is feasible and certified, and the state is inside the set."""
    for speed in (18.0, 19.5):
        state = np.array([-62.5, speed])
        lead = ExternalAgent(3, z=-0.7, lateral=0.0, ahead=True, c=np.array([-1.0, -0.5]), alpha=0.3)
        spec = SafetySpec(barriers=(), state=state, agents=(lead,))
        reports = {}
        for keep in ("barriers", "auto"):
            env = LZCBFShield(gym.make("UrbanCrossing-v0"), keep=keep)
            env.reset(seed=0)
            reports[keep] = env.certify(state, np.array([4.0], dtype=np.float32), spec)[1]
        assert not reports["barriers"]["feasible"] and reports["barriers"]["relaxed"] == []
        assert reports["auto"]["feasible"] and reports["auto"]["certified"] and reports["auto"]["relaxed"] == [3]
        polytope = env.certificate.moving_sets.polytope(agent_set_name(lead.c))
        assert polytope.contains(np.append(state, lead.z))
