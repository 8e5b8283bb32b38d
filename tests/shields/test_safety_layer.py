"""The safety layer (Dalal et al. 2018): its corrections against an independent solver on its own learned rows, its
violations against the bare env's under agents it was not fitted for, no claim ever, and bad use named."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import minimize

pytest.importorskip("torch")

import safe_envs  # noqa: E402,F401
from shields import NotFittedError, SafetyLayerShield  # noqa: E402
from shields.registry import default_shield, make_shield  # noqa: E402

ENV = "LinearExploration-v0"


@pytest.fixture(scope="module")
def layer():
    shield = SafetyLayerShield(gym.make(ENV), seed=0)
    shield.pretrain(steps=2_000, seed=0)
    return shield


AGENTS = {
    "uniform": lambda env, rng: rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32),
    "push high": lambda env, rng: env.action_space.high,
    "push low": lambda env, rng: env.action_space.low,
    "bang-bang": lambda env, rng: env.action_space.high if rng.random() < 0.5 else env.action_space.low,
}


def violation_rate(env, agent, episodes=3):
    """Violating steps per step over seeded episodes (the bare env ends its episodes early, by divergence)."""
    violations = steps = 0
    for episode in range(episodes):
        env.reset(seed=100 + episode)
        rng = np.random.default_rng(episode)
        while True:
            _, _, terminated, truncated, info = env.step(agent(env, rng))
            violations += int(info["violation"])
            steps += 1
            assert info.get("shield", {"certified": False})["certified"] is False  # the layer never claims
            if terminated or truncated:
                break
    return violations / steps, steps


@pytest.mark.parametrize("agent", AGENTS)
def test_far_fewer_violations_than_the_bare_env_and_never_a_claim(layer, agent):
    """Measured (3 episodes each, 2,000 pretraining steps): bare 0.5-0.9 of its steps violate; the layer at most a
    few steps in 600. The layer is not a guarantee: the test asks for a tenth of the bare rate, not for zero."""
    bare, _ = violation_rate(gym.make(ENV), AGENTS[agent])
    held, steps = violation_rate(layer, AGENTS[agent])
    assert bare > 0.3
    assert held <= 0.1 * bare, f"{agent}: {held:.3f} of {steps} steps against bare {bare:.3f}"


def test_corrections_are_the_qp_minimum_of_its_rows_by_an_independent_solver(layer):
    """At 60 random states of the safe box (``|x1| <= 1``, ``|x2| <= 2``) and random actions, the executed action
    against SLSQP on the same learned rows and bounds."""
    rng = np.random.default_rng(1)
    low, high = layer.action_space.low.astype(np.float64), layer.action_space.high.astype(np.float64)
    layer.reset(seed=0)
    spec = layer.safety_spec
    corrected = 0
    for _ in range(60):
        state = rng.uniform([-0.95, -1.9], [0.95, 1.9])
        action = rng.uniform(low, high)
        G, b = layer.layer.rows(state, spec.values(state))
        u, report = layer.certify(state, action.astype(np.float32), spec)
        reference = minimize(lambda v: float(((v - report["u_nominal"]) ** 2).sum()), np.clip(action, low, high),
                             bounds=list(zip(low, high)), constraints=[{"type": "ineq", "fun": lambda v: G @ v - b}],
                             method="SLSQP", options={"ftol": 1e-12, "maxiter": 200})
        if not report["feasible"]:
            assert not reference.success or (G @ reference.x - b).min() < 1e-6  # no action meets the rows there
            continue
        corrected += int(report["intervened"])
        assert (G @ u - b).min() >= -1e-9 and np.all(u >= low) and np.all(u <= high)
        assert np.linalg.norm(u - report["u_nominal"]) <= np.linalg.norm(reference.x - report["u_nominal"]) + 1e-4
        assert report["certified"] is False
    assert corrected >= 10  # the comparison saw corrections, not only passes


def test_one_active_row_is_dalals_closed_form(layer):
    """A push into one barrier: the correction is the half-space projection (the QP's closed-form path)."""
    layer.reset(seed=3)
    solvers = set()
    for _ in range(40):
        _, _, terminated, truncated, info = layer.step(layer.action_space.high)
        solvers.add(info["shield"]["solver"])
        if terminated or truncated:
            break
    assert "closed-form" in solvers


def test_bad_use_is_named():
    fresh = SafetyLayerShield(gym.make(ENV))
    fresh.reset(seed=0)
    with pytest.raises(NotFittedError, match="pretrain"):
        fresh.step(fresh.action_space.high)
    with pytest.raises(ValueError, match="alpha"):
        SafetyLayerShield(gym.make(ENV), alpha=0.0)
    with pytest.raises(ValueError, match="margin"):
        SafetyLayerShield(gym.make(ENV), margin=-1.0)
    with pytest.raises(ValueError, match="steps"):
        fresh.pretrain(steps=1)
    with pytest.raises(ValueError, match="NaN"):
        fresh.fit(np.full((4, 2), np.nan), np.zeros((4, 1)), np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="N >= 2"):
        fresh.fit(np.zeros((4, 2)), np.zeros((3, 1)), np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(TypeError, match="action wrapper"):
        SafetyLayerShield(gym.wrappers.RescaleAction(gym.make(ENV), -1.0, 1.0))
    from safeshield.stress import StressConfig, StressError

    with pytest.raises(StressError, match="reads no model"):  # the faults test a model monitor it does not have
        StressConfig(ENV, shield="safety-layer", fault="wrong-model")


def test_fit_from_a_buffer_and_the_registry():
    """The user's own transitions fit the same rows; the registry's entry pretrains itself and is never the
    default (it certifies nothing)."""
    env = gym.make(ENV)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    states, actions, before, after = [], [], [], []
    for _ in range(400):
        spec = env.unwrapped.safety
        states.append(spec.state)
        before.append(spec.values())
        action = rng.uniform(-5, 5, 1).astype(np.float32)
        actions.append(action)
        _, _, terminated, truncated, _ = env.step(action)
        after.append(env.unwrapped.safety.values())
        if terminated or truncated:
            env.reset()
    shield = SafetyLayerShield(gym.make(ENV))
    assert shield.fit(states, actions, before, after, epochs=20) < 0.2
    registered = make_shield("safety-layer", gym.make(ENV), pretrain_steps=300)
    assert isinstance(registered, SafetyLayerShield) and registered.layer.fitted
    assert default_shield(gym.make(ENV)) == "cbf"


def test_barriers_are_learned_by_name_where_the_set_changes():
    """UrbanCrossing-v0's second vehicle is a barrier only while in sight: pretraining learns both by name, each
    from the steps where it is present; a step's rows are those of its own barriers; an unseen name is an error."""
    shield = SafetyLayerShield(gym.make("UrbanCrossing-v0"))
    shield.pretrain(steps=600, seed=0, epochs=5)
    names = shield.layer.barrier_names
    assert len(names) == 2
    G, b = shield.layer.rows(np.zeros(2), [1.0], names=names[1:])
    assert G.shape == (1, 1) and b.shape == (1,)
    with pytest.raises(ValueError, match="not those it was fitted on"):
        shield.layer.rows(np.zeros(2), [1.0], names=("a barrier it never saw",))
    shield.reset(seed=0)
    _, _, _, _, info = shield.step(shield.action_space.high)
    assert info["shield"]["certified"] is False
