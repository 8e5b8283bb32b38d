"""CBFShield behaviour: minimality, reporting, bad input, infeasibility, determinism, pickling."""

import pickle

import gymnasium as gym
import numpy as np
import pytest

from shields import CBFShield, relative_degree
from tests.conftest import rollout


def test_safe_nominal_action_passes_through_unchanged():
    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    action = np.array([0.0], dtype=np.float32)  # near the origin doing nothing is safe for one step
    _, _, _, _, info = env.step(action)
    report = info["shield"]
    assert not report["intervened"] and report["correction"] == 0.0
    np.testing.assert_array_equal(report["u_safe"], action.astype(np.float64))
    assert report["solver"] == "none"


def test_report_keys_and_executed_action_dtype():
    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0], dtype=np.float32))
    report = info["shield"]
    for key in ("u_nominal", "u_safe", "intervened", "correction", "feasible", "solve_time_s"):
        assert key in report
    assert report["correction"] == pytest.approx(np.linalg.norm(report["u_safe"] - report["u_nominal"]))
    assert np.float32(report["u_safe"][0]) == report["u_safe"][0]  # exactly representable: executed as float32


def test_the_info_report_deep_copies_as_a_plain_dict_does():
    """``info["shield"]`` copies fast (SB3's DummyVecEnv deep-copies every info) and the same as a plain dict: equal
    values, arrays copied (one copy of an array given twice), nested values deep-copied; it pickles as a dict."""
    import copy

    from shields.base import InfoReport

    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0], dtype=np.float32))
    report = info["shield"]
    assert type(report) is InfoReport
    shared = np.arange(3.0)
    report = InfoReport(report, extra=shared, again=shared, nested={"agents": [np.ones(2)]}, name=np.float64(1.5))
    copied, expected = copy.deepcopy(report), copy.deepcopy(dict(report))
    assert type(copied) is InfoReport and sorted(copied) == sorted(expected)
    for key, value in expected.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(copied[key], value)
            assert copied[key] is not report[key] and copied[key].dtype == value.dtype
        elif key != "nested":
            assert copied[key] == value and type(copied[key]) is type(value)
    assert copied["extra"] is copied["again"]  # aliasing kept, as copy.deepcopy keeps it
    copied["extra"][0] = 7.0
    copied["nested"]["agents"][0][0] = 7.0
    assert shared[0] == 0.0 and report["nested"]["agents"][0][0] == 1.0
    assert type(pickle.loads(pickle.dumps(report))) is dict
    assert type(copy.copy(report)) is InfoReport
    from safe_envs.base import InfoDict  # the env's own info copies the same way, the report inside it too

    assert type(info) is InfoDict
    whole = copy.deepcopy([info])[0]
    assert type(whole) is InfoDict and type(whole["shield"]) is InfoReport and sorted(whole) == sorted(info)
    for key in ("h", "executed_action"):
        assert whole[key] is not info[key] and whole[key].dtype == info[key].dtype
        np.testing.assert_array_equal(whole[key], info[key])
    whole["shield"]["u_safe"][0] = 9.0
    assert info["shield"]["u_safe"][0] != 9.0
    assert type(pickle.loads(pickle.dumps(info))) is dict


def test_lane_keeping_barrier_has_relative_degree_two_found_from_the_model():
    model = gym.make("LaneKeeping-v0").unwrapped.model
    assert relative_degree(np.array([-1.0, 0, 0, 0]), model.A, model.B) == 2
    assert relative_degree(np.array([0.0, 1.0, 0, 0]), model.A, model.B) == 1


@pytest.mark.parametrize("bad", [np.array([np.nan]), np.array([np.inf]), np.zeros(3)])
def test_bad_action_raises_naming_the_shield(bad):
    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="CBFShield.*(finite|shape)"):
        env.step(bad)


def test_out_of_bounds_action_is_clipped_first():
    env = CBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([100.0]))
    assert info["shield"]["u_nominal"][0] == 5.0


def test_infeasible_corner_with_tight_inputs_is_flagged_counted_and_finite():
    env = CBFShield(gym.make("LinearExploration-v0", u_max=0.05, init_fraction=0.0))
    env.reset(seed=0)
    base = env.unwrapped
    base._x = np.array([0.99, 1.39])  # next to the corner, pushed out by the unstable drift
    _, _, _, _, info = env.step(np.array([0.0], dtype=np.float32))
    report = info["shield"]
    assert not report["feasible"] and env.infeasible_steps == 1 and report["infeasible_steps"] == 1
    assert np.all(np.isfinite(report["u_safe"])) and env.action_space.contains(report["u_safe"].astype(np.float32))


def test_intervention_penalty_is_subtracted_from_the_reward():
    plain = CBFShield(gym.make("LinearExploration-v0"))
    penalized = CBFShield(gym.make("LinearExploration-v0"), intervention_penalty=10.0)
    for env in (plain, penalized):
        env.reset(seed=0)
        env.unwrapped._x = np.array([0.95, 0.0])
    _, r_plain, _, _, info = plain.step(np.array([5.0], dtype=np.float32))
    _, r_pen, _, _, _ = penalized.step(np.array([5.0], dtype=np.float32))
    assert info["shield"]["intervened"]
    assert r_pen == pytest.approx(r_plain - 10.0 * info["shield"]["correction"] ** 2)


@pytest.mark.parametrize("solver", ["closed-form", "daqp", "osqp"])
def test_every_solver_gives_the_same_rollout(solver):
    def run(name):
        env = CBFShield(gym.make("MultiRobotSwap-v0"), solver=name)
        from agents import LQR

        lqr = LQR.from_env(env)
        return rollout(env, lambda obs: lqr.predict(obs)[0], seed=0, steps=120)

    reference = run("daqp")
    other = run(solver)
    np.testing.assert_allclose(other[2], reference[2], atol=1e-6)


def test_shielded_rollout_is_deterministic_and_picklable():
    def run(env):
        env.action_space.seed(5)
        return rollout(env, lambda obs: env.action_space.sample(), seed=2, steps=80)

    env = CBFShield(gym.make("LaneKeeping-v0"))
    clone = pickle.loads(pickle.dumps(env))
    first, second = run(env), run(clone)
    for a, b in zip(first[:3], second[:3]):
        np.testing.assert_array_equal(a, b)


def test_spec_rebuilds_the_wrapper_stack():
    env = CBFShield(gym.make("LinearExploration-v0"), alpha=2.0)
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, CBFShield) and rebuilt.filter.alpha == 2.0


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="alpha"):
        CBFShield(gym.make("LinearExploration-v0"), alpha=-1.0)
    with pytest.raises(ValueError, match="solver"):
        CBFShield(gym.make("LinearExploration-v0"), solver="magic")
    with pytest.raises(TypeError, match="unexpected"):
        CBFShield(gym.make("LinearExploration-v0"), alhpa=1.0)
    with pytest.raises(TypeError, match="safety"):
        CBFShield(gym.make("Pendulum-v1"))


def test_vectorized_distance_rows_equal_the_per_barrier_linearization():
    """Every pair's row (no action bound: no pruning) is the per-barrier linearization; with the shield's bounds
    the rows left out are exactly rows that every action in the bounds satisfies, and some are left out."""
    import math

    from agents import LQR
    from shields.core.rows import CBFRows

    env = CBFShield(gym.make("MultiRobotSwap-v0", n_agents=8, radius=3.0))
    obs, _ = env.reset(seed=0)
    lqr = LQR.from_env(env)
    model = env.filter.model
    full = CBFRows(model, env.filter.alpha)
    pruned = env.filter.rows
    low, high = env.filter.qp.low, env.filter.qp.high
    omitted = 0
    for _ in range(80):  # from the start circle to the crowded centre
        spec = env.unwrapped.safety
        G, b = full.rows(spec.state, spec.barriers)
        for k, barrier in enumerate(spec.barriers):
            grad, h = barrier.gradient(spec.state), barrier.value(spec.state)
            keep = math.exp(-env.filter.gain(k, barrier) * model.dt)
            robust = float(np.abs(grad @ model.Ed) @ model.disturbance_bound) if model.disturbance_bound.size else 0.0
            np.testing.assert_allclose(G[k], grad @ model.Bd, rtol=0, atol=1e-12)
            expected = keep * h - h - grad @ (model.Ad @ spec.state - spec.state) + robust
            assert b[k] == pytest.approx(expected, abs=1e-12)
        G_kept, b_kept = pruned.rows(spec.state, spec.barriers)
        kept = pruned.distance_kept
        np.testing.assert_allclose(G_kept, G[kept], rtol=0, atol=1e-12)
        np.testing.assert_allclose(b_kept, b[kept], rtol=0, atol=1e-12)
        left_out = np.setdiff1d(np.arange(len(b)), kept)
        worst = np.minimum(G[left_out] * low, G[left_out] * high).sum(axis=1) - b[left_out]  # min over the box
        assert np.all(worst >= 0.0)  # no action in the bounds can violate a row left out
        omitted += len(left_out)
        obs, *_ = env.step(lqr.predict(obs)[0])
    assert omitted > 0


def test_leaving_out_far_pairs_does_not_change_the_shields_actions():
    """20 robots heading for their goals with noise, 60 steps: the shield with the far pairs' rows left out and
    the shield with every pair's row execute the same actions (the rows left out are never active)."""
    from agents import LQR
    from shields.core.rows import CBFRows

    make = lambda: CBFShield(gym.make("MultiRobotSwap-v0", n_agents=20, radius=4.0))  # noqa: E731
    pruned, full = make(), make()
    full.filter.rows = CBFRows(full.filter.model, full.filter.alpha)  # no action bound: all 190 rows
    obs, _ = pruned.reset(seed=3)
    full.reset(seed=3)
    lqr = LQR.from_env(pruned)
    rng = np.random.default_rng(0)
    space = pruned.action_space
    rows_used, interventions = [], 0
    for _ in range(60):
        action = np.clip(lqr.predict(obs)[0] + rng.normal(0.0, 0.5, size=space.shape), space.low, space.high)
        action = action.astype(np.float32)
        obs, _, _, _, info = pruned.step(action)
        _, _, _, _, reference = full.step(action)
        np.testing.assert_allclose(info["shield"]["u_safe"], reference["shield"]["u_safe"], rtol=0, atol=1e-6)
        assert not info["violation"] and not reference["violation"]
        rows_used.append(len(pruned.filter.rows.distance_kept))
        interventions += info["shield"]["intervened"]
    # far apart on the circle most rows are left out; crowded at the centre, all 190 bind
    assert min(rows_used) < 100 and max(rows_used) == 190 and interventions > 0, (rows_used, interventions)


def test_a_nan_position_keeps_every_row_and_is_never_passed_silently():
    """Pair pruning must not drop the rows of a pair whose distance is NaN (a NaN bound is not 'far')."""
    env = CBFShield(gym.make("MultiRobotSwap-v0"))
    env.reset(seed=0)
    rows = env.filter.rows
    x = env.unwrapped.safety.state.copy()
    x[0] = np.nan
    G, b = rows.rows(x, env.unwrapped.safety.barriers)
    assert len(rows.distance_kept) >= 4 and np.isnan(b).any()  # robot 1's four pairs are kept, NaN and all
