"""LZCBFShield (§4.3, Algorithm 3): no crash in the three scenarios where the LQR alone crashes; the identifier."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents.barrier_certified import BarrierCertifiedController
from safe_envs.spec import SafetySpec
from safe_envs.urban_crossing import UrbanCrossingEnv
from shields import LZCBFShield, SafetyAwareIdentifier


class SensedOnlyEnv(UrbanCrossingEnv):
    """UrbanCrossing whose .safety carries no oracle barriers at all: only the sensed agents."""

    def _safety_spec(self):
        return SafetySpec(barriers=(), state=self._x, agents=self._sensed_agents())


def episodes(scenario, seeds, shield=True, **kwargs):
    return [BarrierCertifiedController(gym.make("UrbanCrossing-v0", scenario=scenario), shield=shield,
                                       shield_kwargs=kwargs).rollout(seed=s) for s in seeds]


@pytest.mark.parametrize("scenario", [1, 2, pytest.param(3, marks=pytest.mark.slow)])
def test_no_crash_where_the_lqr_alone_crashes(scenario):
    seeds = range(8)
    shielded = episodes(scenario, seeds)
    alone = episodes(scenario, seeds, shield=False)
    assert sum(run.crashed for run in alone) == 8  # Fig. 4.5b, so the check can fail
    assert sum(run.crashed for run in shielded) == 0  # 8 seeded episodes of 40 s, Table 4.1's initial weights
    assert all(run.min_headway >= 0 and run.infeasible_steps == 0 for run in shielded)


def test_constraining_vehicle_2_only_once_it_is_in_the_lane_is_too_late_here():
    """Remark 4.12's thesis option: at dt = 0.1 s and |u| <= 4 m/s^2 the ego cannot always stop in time."""
    late = episodes(1, range(4), conservative=False)
    assert sum(run.crashed for run in late) == 4


def test_scenario_1_story_and_weights():
    run = episodes(1, [0])[0]
    before_cross = run.ego[run.ego[:, 0] < -30.0]
    assert before_cross[:, 1].min() < 0.5 * before_cross[:, 1].max()  # slows for vehicle 2
    assert run.ego[-1, 0] < 0.0 and abs(run.ego[-1, 1]) < 0.1  # follows vehicle 3, stops short of the origin
    # scenario 1: the model is exact (the O(dt^2) filter bias is below the tolerance)
    assert run.weights[3][-1, 1] == pytest.approx(-0.1, abs=1e-4)
    assert run.weights[2][-1, 1] == pytest.approx(0.0, abs=1e-6)  # vehicle 2's y never changes


def test_set_error_converges_exponentially_and_faster_with_replay():
    with_replay, without = episodes(1, [0])[0], episodes(1, [0], replay=False)[0]

    def settle(run, tolerance):
        t, error = run.set_errors[3].T
        return t[np.flatnonzero(np.abs(error) > tolerance)[-1]]

    t, error = with_replay.set_errors[3].T
    early, late = np.abs(error[(t > 0.2) & (t < 0.5)]).max(), np.abs(error[(t > 2.0) & (t < 3.0)]).max()
    assert late < 1e-4 * early  # exponential: four decades in about two seconds
    for tolerance in (1e-2, 1e-4, 1e-6):
        assert settle(with_replay, tolerance) < settle(without, tolerance)


def test_agents_appear_and_vanish():
    env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=1), W0={2: -0.2, 3: 0.1})
    obs, _ = env.reset(seed=0)
    watched, constrained = [], []
    for _ in range(120):
        obs, _, terminated, _, info = env.step(np.zeros(1, dtype=np.float32))
        watched.append(2 in info["shield"]["watched"])
        constrained.append(2 in info["shield"]["agents"])
        assert 1 not in info["shield"]["watched"]  # vehicle 1 stays in its lane: never risky
    first, last = watched.index(True), len(watched) - 1 - watched[::-1].index(True)
    assert 0 < first < last < len(watched) - 1  # vehicle 2 appears, is watched, then leaves
    assert not any(watched[last + 1:]) and constrained[first]  # conservative: constrained from first sight


def test_the_shield_needs_no_oracle_barriers_and_holds_past_the_time_limit():
    """No barriers in .safety, only the sensed agents; no time limit: 1,000 steps (100 s) on the tail of vehicle 3."""
    env = gym.wrappers.TimeLimit(LZCBFShield(SensedOnlyEnv(scenario=1), W0={2: -0.2, 3: 0.1}), 1000)
    run = BarrierCertifiedController(env).rollout(seed=1)
    assert len(run.t) == 1001 and not run.crashed and run.min_headway >= 0


def test_identifier_recovers_the_model_and_reports_rank():
    ident = SafetyAwareIdentifier(0.1, dt=0.1)
    z = np.array([-12.0])
    ident.start(z)
    for _ in range(60):
        z = z * np.exp(-0.1 * 0.1)
        ident.update(z)
    assert ident.rank_ok and ident.W[0, 0] == pytest.approx(-0.1, abs=1e-4)  # -0.100005: the filters' O(dt^2) bias
    assert abs(ident.set_error) < 1e-6
    with pytest.raises(ValueError, match="z must be"):
        ident.update([np.nan])
    with pytest.raises(ValueError, match="a must be"):
        SafetyAwareIdentifier(0.0, dt=0.1, a=0.0)



def test_the_stacks_moments_give_the_sum_of_each_samples_normal_equations():
    """(4.29)'s replayed terms from the stack's two moments equal the per-sample Kronecker sums they replace, for
    a two-dimensional agent with a three-term basis and a projection K K' of a random K."""
    rng = np.random.default_rng(5)
    ident = SafetyAwareIdentifier(rng.normal(size=(2, 3)), dt=0.1, stack_size=6,
                                  basis=lambda z: np.array([z[0], z[1], z[0] * z[1]]))
    z = rng.normal(size=2)
    for _ in range(30):
        z = z + 0.1 * np.sin(z) + 0.05 * rng.normal(size=2)
        ident.update(z, K=rng.normal(size=2))
    assert len(ident.stack) == 6
    K = rng.normal(size=2)
    projection = np.outer(K, K)
    parts = [SafetyAwareIdentifier._normal_equations(sample, projection) for sample in ident.stack]
    hh, rh = ident._stack_moments()
    np.testing.assert_allclose(np.kron(hh, projection), sum(H for H, _ in parts), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose((projection @ rh).reshape(-1, order="F"), sum(f for _, f in parts), rtol=1e-12,
                               atol=1e-14)

def test_infeasible_headway_gives_the_least_violating_action():
    env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=2))
    env.reset(seed=0)
    env.unwrapped._x = np.array([-13.0, 8.0])  # 1 m behind vehicle 3 at 8 m/s: no braking keeps the headway
    _, _, _, _, info = env.step(np.array([4.0], dtype=np.float32))
    assert not info["shield"]["feasible"] and env.infeasible_steps == 1
    assert np.isfinite(info["shield"]["u_safe"]).all() and info["shield"]["u_safe"][0] == pytest.approx(-4.0)


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan], dtype=np.float32), "LZCBFShield: action must be finite"),
    (np.zeros(2), r"LZCBFShield: action must have shape \(1,\)"),
])
def test_bad_actions_raise(action, match):
    env = LZCBFShield(gym.make("UrbanCrossing-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="x_min"):
        LZCBFShield(gym.make("UrbanCrossing-v0"), x_min=-1.0)
    with pytest.raises(ValueError, match="alpha"):
        LZCBFShield(gym.make("UrbanCrossing-v0"), alpha=0.0)
    with pytest.raises(TypeError, match="no .safety"):
        LZCBFShield(gym.make("Pendulum-v1"))
