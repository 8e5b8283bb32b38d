"""Regression tests for failures that used to pass silently or crash mid-episode (issue #15, first part)."""

import copy

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import AffineBarrier, LinearModel, SafetySpec
from shields import CBFFilter, LZCBFShield


def test_coincident_robots_go_to_the_least_violating_action_instead_of_raising():
    env = gym.make("MultiRobotSwap-v0")
    env.reset(seed=0)
    model, space = env.unwrapped.model, env.action_space
    filt = CBFFilter(model, space.low, space.high)
    positions = env.unwrapped.safety.state.copy()
    positions[2:4] = positions[0:2]  # robots 1 and 2 on the same spot: no direction between them
    spec = SafetySpec(env.unwrapped.barriers, positions)
    u, report = filt.certify(positions, np.zeros(space.shape[0]), spec)
    assert not report["feasible"] and report["solver"] in ("slack", "backup")
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= space.high)
    apart = positions.copy()
    apart[2] += 0.5  # the same robots half a metre apart: feasible again
    assert filt.certify(apart, np.zeros(space.shape[0]), SafetySpec(env.unwrapped.barriers, apart))[1]["feasible"]


def test_the_row_cache_tells_barriers_apart_by_their_gain():
    model = LinearModel(A=[[0.0]], B=[[1.0]], dt=0.1)
    filt = CBFFilter(model, np.array([-1.0]), np.array([1.0]))
    state = np.array([0.5])
    slow, fast = (AffineBarrier("x <= 1", c=np.array([-1.0]), d=1.0, alpha=alpha) for alpha in (0.1, 10.0))
    b_slow = filt.constraints(state, (slow,))[1]
    b_fast = filt.constraints(state, (fast,))[1]  # same name and normal, another gain: other rows
    expected = [np.exp(-alpha * 0.1) * 0.5 - 0.5 for alpha in (0.1, 10.0)]  # keep h - h(x+ without u)
    assert b_slow[0] == pytest.approx(expected[0]) and b_fast[0] == pytest.approx(expected[1])


def test_lzcbf_certify_has_no_side_effects_and_validates_its_input():
    env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=1))
    env.reset(seed=0)
    for _ in range(5):  # vehicle 2 comes into view: identifiers start
        env.step(np.array([2.0], dtype=np.float32))
    before = copy.deepcopy((env.filter._lateral, sorted(env.filter.identifiers, key=str)))
    state = env.safety_spec.state
    first = env.certify(state, np.array([4.0], dtype=np.float32))
    second = env.certify(state, np.array([4.0], dtype=np.float32))
    assert np.array_equal(first[0], second[0]) and first[1]["watched"] == second[1]["watched"]
    assert (env.filter._lateral, sorted(env.filter.identifiers, key=str)) == before
    with pytest.raises(ValueError, match="LZCBFShield: action must be finite"):
        env.certify(state, np.array([np.nan], dtype=np.float32))


def test_arcbf_refuses_a_barrier_of_relative_degree_two():
    from shields import ARCBFShield
    from tests.shields.test_user_env import Cart

    class TimedCart(Cart):
        dt = 0.05  # the step period the AR-CBF needs

    env = ARCBFShield(TimedCart(), A0=[[0.0, 1.0], [0.0, 0.0]], B0=[[0.0], [1.0]], prior_bound=0.01)
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"'x <= 1' has relative degree 2 in the prior model"):
        env.step(np.array([2.0], dtype=np.float32))  # the cart offers no static barriers: the first step checks


def test_arcbf_refuses_a_dt_its_bound_cannot_cover_and_names_the_largest_that_works():
    from shields import ARCBFShield

    with pytest.raises(ValueError, match=r"at dt = 0.2 s .* Use dt < 0.1\d+ s"):
        ARCBFShield(gym.make("LinearExploration-v0", dt=0.2))
    ARCBFShield(gym.make("LinearExploration-v0", dt=0.15))  # below the limit: accepted


def test_cbf_shield_refuses_barriers_that_move_without_a_forecast():
    from shields import CBFShield
    from shields.registry import ShieldNotApplicableError, check_applicable

    env = gym.make("HighwayIntersection-v0")  # headways to vehicles highway-env drives: no d_next
    with pytest.raises(TypeError, match="move without a forecast"):
        CBFShield(env)
    with pytest.raises(ShieldNotApplicableError, match="move without a forecast"):
        check_applicable("cbf", env)
    check_applicable("lzcbf", env)  # the shield that learns the others' motion still applies
    check_applicable("cbf", gym.make("UrbanCrossing-v0"))  # urban's barriers carry d_next


def test_a_moving_barrier_of_relative_degree_two_is_refused():
    """The high-order chain's later stages would need offsets more than one step ahead (they used d instead)."""
    model = LinearModel(A=[[0.0, 1.0], [0.0, 0.0]], B=[[0.0], [1.0]], dt=0.1)
    filt = CBFFilter(model, np.array([-1.0]), np.array([1.0]))
    state = np.zeros(2)
    still = AffineBarrier("x <= wall", c=np.array([-1.0, 0.0]), d=1.0)
    moving = AffineBarrier("x <= wall", c=np.array([-1.0, 0.0]), d=1.0, d_next=0.9)
    filt.certify(state, np.zeros(1), SafetySpec((still,), state))
    with pytest.raises(ValueError, match="moves .* relative degree 2"):
        filt.certify(state, np.zeros(1), SafetySpec((moving,), state))


def test_an_action_at_the_edge_of_what_passes_unchanged_does_not_violate():
    """From a start on the box's edge (x2 = 1.4), the float32 action just past the row's boundary -- within the
    solvers' 1e-9 tolerance, which the shield used to accept -- reached h = -7.7e-10. Rows must now hold with a
    rounding margin; the action is projected instead."""
    from shields import CBFShield

    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0, options={"state": np.array([-0.89, 1.4])})
    spec = env.unwrapped.safety
    G, b = env.filter.constraints(spec.state, spec.barriers)
    row = int(np.argmin(np.abs(b)))  # the row of the barrier at its boundary (h = 0)
    a = G[row, 0]
    u = np.float32(b[row] / a)
    while a * np.float64(u) - b[row] >= 0:  # walk to the first float32 past the boundary
        u = np.nextafter(u, np.float32(-np.sign(a) * 10), dtype=np.float32)
    assert -1e-9 * (1 + abs(b[row])) <= a * np.float64(u) - b[row] < 0  # within the old tolerance
    info = env.step(np.array([u], dtype=np.float32))[4]
    assert not info["violation"] and info["shield"]["feasible"] and info["shield"]["solver"] != "none"


def test_arcbf_refuses_a_prior_that_says_the_plant_is_disturbed():
    from safe_envs.spec import ModelPrior
    from shields import ARCBFShield

    env = gym.make("LinearExploration-v0")
    prior = env.unwrapped.model_prior
    env.unwrapped.model_prior = ModelPrior(prior.A, prior.B, prior.bound, disturbed=True)
    with pytest.raises(TypeError, match="has a disturbance .* would be unsound"):
        ARCBFShield(env)
