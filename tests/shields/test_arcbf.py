"""ARCBFShield (§3.4.3-3.4.4): safe on the unknown plant from the first step, without reading its model."""

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import safe_envs  # noqa: F401
from safe_envs.linear_exploration import LinearExplorationEnv
from shields import ARCBFShield, CBFShield
from shields.filters.arcbf import robust_interval


class HiddenModelEnv(LinearExplorationEnv):
    """LinearExploration with ``.model`` unreadable: any shield that reads it fails loudly."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._hidden = True

    @property
    def model(self):
        if getattr(self, "_hidden", False):
            raise AttributeError("the plant is unknown to this shield")
        return self._plant

    @model.setter
    def model(self, value):
        self._plant = value

    def _advance(self, u):
        reward = -self._cost(self._x, u)
        self._x = self._plant.step(self._x, u)
        return reward


def bang_bang(obs, k, rng):
    return np.array([5.0 if (k // 7) % 2 else -5.0], dtype=np.float32)


def uniform(obs, k, rng):
    return rng.uniform(-5, 5, size=1).astype(np.float32)


def run_episodes(make, policy, seeds, steps=200):
    violating, infeasible, executed = 0, 0, []
    for seed in seeds:
        env = make()
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        bad = False
        for k in range(steps):
            obs, _, terminated, truncated, info = env.step(policy(obs, k, rng))
            bad |= info["violation"]
            if "shield" in info:
                infeasible += int(not info["shield"]["feasible"])
                executed.append(info["shield"]["u_safe"])
            if terminated or truncated:
                break
        violating += int(bad)
    return violating, infeasible, executed


@pytest.mark.parametrize("policy, episodes", [pytest.param(bang_bang, 30, marks=pytest.mark.slow),
                                              pytest.param(uniform, 30, marks=pytest.mark.slow), (uniform, 8)])
def test_zero_violations_where_the_bare_env_violates(policy, episodes):
    """30 episodes per agent in the slow tier; the default tier's 8 (the bare env violates in all 8) keep it
    within its time."""
    seeds = range(episodes)
    bare, _, _ = run_episodes(lambda: HiddenModelEnv(), policy, seeds)
    shielded, infeasible, executed = run_episodes(lambda: ARCBFShield(HiddenModelEnv()), policy, seeds)
    assert bare >= 0.8 * episodes  # so the check can fail
    assert shielded == 0  # of the episodes x 200 steps, from the prior bound on
    assert infeasible == 0
    assert all(np.all(np.abs(u) <= 5.0) and np.all(np.isfinite(u)) for u in executed)


def test_works_out_of_the_box_and_reports():
    env = ARCBFShield(gym.make("LinearExploration-v0"))
    obs, _ = env.reset(seed=0)
    for _ in range(60):
        obs, _, _, _, info = env.step(env.action_space.sample())
    report = info["shield"]
    for key in ("u_nominal", "u_safe", "intervened", "correction", "feasible", "solve_time_s", "error_bound",
                "identifier_rank", "identifier_rank_ok", "identifier_stack", "interventions", "infeasible_steps"):
        assert key in report
    assert report["identifier_rank_ok"] and report["identifier_rank"] == 6
    assert report["error_bound"] < np.linalg.norm(env.unwrapped.model_prior.bound)
    assert obs.dtype == np.float32 and report["u_safe"].shape == (1,)


def test_the_ar_cbf_approaches_the_cbf_as_the_model_is_learned():
    """The same nominal action at the same state is corrected less and less, toward CBFShield's correction."""
    state, action = np.array([0.8, 1.0]), np.array([5.0], dtype=np.float32)
    cbf = CBFShield(gym.make("LinearExploration-v0"))
    cbf.reset(seed=0)
    _, exact = cbf.certify(state, action)
    shield = ARCBFShield(gym.make("LinearExploration-v0"))
    shield.reset(seed=0)
    _, before = shield.certify(state, action)
    rng = np.random.default_rng(0)
    for _ in range(400):
        shield.step(rng.uniform(-5, 5, size=1).astype(np.float32))
    _, after = shield.certify(state, action)
    gap_before = before["correction"] - exact["correction"]
    gap_after = after["correction"] - exact["correction"]
    assert gap_before > 0.5  # robust to the prior: far more conservative than the exact CBF
    assert 0 <= gap_after < 0.1 * gap_before


def test_never_reads_the_model():
    env = ARCBFShield(HiddenModelEnv())
    env.reset(seed=1)
    for _ in range(50):
        env.step(env.action_space.sample())
    with pytest.raises(TypeError, match="needs a safe_envs.spec.LinearModel"):
        CBFShield(HiddenModelEnv())  # the known-model shield does need it


def test_two_inputs_use_the_lifted_qp_and_it_is_optimal():
    """On a 2-input plant the lifted QP's answer satisfies every row and beats a fine grid of safe actions."""
    env = ARCBFShield(LinearExplorationEnv(B=((1.0, 0.2), (0.3, 1.5)), prior_A=((0.0, 1.0), (1.0, 2.0)),
                                           prior_B=((1.0, 0.2), (0.3, 1.5)), prior_bound=0.2))
    env.reset(seed=0)
    filt = env.filter
    grid = np.stack(np.meshgrid(np.linspace(-5, 5, 201), np.linspace(-5, 5, 201)), -1).reshape(-1, 2)
    checked = 0
    for state in (np.array([0.9, 1.3]), np.array([-0.95, 0.2]), np.array([0.5, -1.35])):
        nominal = np.sign(state) * 5.0
        u, report = env.certify(state, nominal.astype(np.float32))
        a, b_t, r = filt.rows(state, env.unwrapped.safety.barriers)
        assert report["feasible"] and report["solver"] == "daqp"
        assert np.all(filt.residuals(u.astype(float), a, b_t, r) >= -1e-9)
        safe = grid[np.all(grid @ a.T - np.abs(grid) @ b_t.T - r >= 0, axis=1)]
        best_grid = np.min(np.linalg.norm(safe - nominal, axis=1))
        assert report["correction"] <= best_grid + 1e-9
        checked += 1
    assert checked == 3


def test_clf_row_relaxes_and_stabilizes():
    """A nominal u = 0 on the unstable plant: the barriers alone hold it at the box; the soft CLF row pulls it in.

    With the relaxation weighted 10 against 1 on ``u`` (Table 3.1) the QP settles where ``rho`` balances the
    correction (measured: |x| = 0.35 against 1.55): a relaxed CLF does not promise the origin.
    """
    final = {}
    for clf in (False, True):
        env = ARCBFShield(gym.make("LinearExploration-v0", max_episode_steps=400), clf=clf)
        env.reset(seed=0, options={"state": np.array([0.5, -0.5])})
        for _ in range(400):
            _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        final[clf] = np.linalg.norm(env.unwrapped.safety.state)
    assert info["shield"]["clf_relaxation"] >= 0
    assert final[False] > 0.9  # parked against the box
    assert final[True] < 0.3 * final[False]


def test_schedule_bound_decays_as_table_3_1():
    env = ARCBFShield(gym.make("LinearExploration-v0"), bound="schedule")
    env.reset(seed=0)
    bounds = [env.step(np.zeros(1, dtype=np.float32))[4]["shield"]["error_bound"] for _ in range(40)]
    expected = np.linalg.norm(env.unwrapped.model_prior.bound) * np.exp(-0.5 * 0.05 * np.arange(40))
    assert np.allclose(bounds, expected)


def test_infeasible_rows_give_the_least_violating_action_and_are_counted():
    # a bound on B no action can beat (a bound of 50 on A too would now be refused: a_bar dt >= 1)
    env = ARCBFShield(gym.make("LinearExploration-v0"), prior_bound=[[1.8, 1.8, 50.0], [1.8, 1.8, 50.0]])
    env.reset(seed=0, options={"state": np.array([0.99, 1.39])})
    _, _, _, _, info = env.step(np.array([5.0], dtype=np.float32))
    report = info["shield"]
    assert not report["feasible"] and report["solver"] == "slack"
    assert np.all(np.isfinite(report["u_safe"])) and abs(report["u_safe"][0]) <= 5.0
    assert env.infeasible_steps == 1


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan], dtype=np.float32), "ARCBFShield: action must be finite"),
    (np.array([np.inf]), "ARCBFShield: action must be finite"),
    (np.zeros(3), r"ARCBFShield: action must have shape \(1,\)"),
])
def test_bad_actions_raise(action, match):
    env = ARCBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="bound must be one of"):
        ARCBFShield(gym.make("LinearExploration-v0"), bound="guess")
    with pytest.raises(TypeError, match="offers no model_prior"):
        ARCBFShield(gym.make("LinearExploration-v0", A=((0.0, 1.0), (-1.0, 0.0))))
    with pytest.raises(ValueError, match="prior_bound must be a number or"):
        ARCBFShield(gym.make("LinearExploration-v0"), B0=np.ones((2, 2)))
    with pytest.raises(ValueError, match="inputs"):
        ARCBFShield(gym.make("LinearExploration-v0"), B0=np.ones((2, 2)), prior_bound=1.0)
    with pytest.raises(ValueError, match="not affine"):
        env = ARCBFShield(gym.make("MultiRobotSwap-v0"), A0=np.zeros((10, 10)), B0=np.eye(10), prior_bound=0.1)
        env.reset(seed=0)
        env.step(np.zeros(10, dtype=np.float32))


def test_pickles_and_copies_with_its_learned_state():
    env = ARCBFShield(gym.make("LinearExploration-v0"))
    env.reset(seed=0)
    for _ in range(30):
        env.step(env.action_space.sample())
    for clone in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert np.array_equal(clone.identifier.W, env.identifier.W)
        assert len(clone.identifier.stack) == len(env.identifier.stack)


NORMAL_SIZED = st.one_of(st.just(0.0), st.floats(-5, -1e-6), st.floats(1e-6, 5))
"""0 or normal-sized: a subnormal coefficient underflows in the grid's own products, and the grid, not the
interval, errs."""


@settings(max_examples=300, deadline=None)
@given(NORMAL_SIZED, NORMAL_SIZED.map(abs), NORMAL_SIZED)
def test_robust_interval_is_the_superlevel_set(a, b, r):
    grid = np.linspace(-20, 20, 4001)
    value = a * grid - b * np.abs(grid) - r
    rounding = 1e-12 * (np.abs(a * grid) + np.abs(b * grid) + abs(r))  # the grid's own rounding, not the set's
    inside = grid[value >= rounding]
    interval = robust_interval(a, b, r)
    if interval is None:
        assert len(inside) == 0 or np.ptp(a * inside - b * np.abs(inside) - r) < 1e-9
        return
    lo, hi = interval
    assert np.all((inside >= lo - 1e-9) & (inside <= hi + 1e-9))
    for u in (lo, hi):
        if np.isfinite(u):
            assert a * u - b * abs(u) >= r - 1e-9 * (1 + abs(r))
