"""Algorithm 1 (``SafeOffPolicyRL``): LQR recovered without the barrier, safety with it, data checks.

Data: ``LaneKeeping-v0`` at dt = 0.005 s on a straight road, 400 intervals of 10 steps (20 s of driving)
under ``SafeBehaviour.lane_keeping`` with half the LQR gain. Closed loop: the default curvature schedule
(step to 0.1 rad/s at 3 s), 10 s simulated at dt = 0.005 s (the learned policy is continuous-time; at the
env's 0.05 s its fast mode is not resolved and the sampled loop chatters), ``terminate_on_violation=False``
so every step is checked.
"""

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

import safe_envs  # noqa: F401
from agents import InsufficientDataError, NotConvergedError, SafeBehaviour, SafeOffPolicyRL


def data_env(printed_model=False):
    return gym.make("LaneKeeping-v0", dt=0.005, disturbance_schedule=((0.0, 0.0),), terminate_on_violation=False,
                    max_episode_steps=1000, printed_model=printed_model)


class ModelHidden(gym.Wrapper):
    """The learner's view of the env: everything but the model."""

    class _View:
        def __init__(self, base):
            self._base = base

        def __getattr__(self, name):
            if name == "model":
                raise AttributeError("the learner must not read the model")
            return getattr(self._base, name)

    @property
    def unwrapped(self):
        return self._View(self.env.unwrapped)


def behaviour_for(env):
    behaviour = SafeBehaviour.lane_keeping(env)
    behaviour.K = 0.5 * behaviour.K
    return behaviour


def learn(seed, gamma, printed_model=False, **kwargs):
    env = data_env(printed_model)
    behaviour = behaviour_for(env)
    learner = SafeOffPolicyRL(ModelHidden(env), gamma=gamma, **kwargs)
    result = learner.fit(learner.collect(behaviour, intervals=400, seed=seed, episode_intervals=100))
    return learner, result


def worst_lateral_displacement(policy, printed_model=False, episodes=5):
    env = gym.make("LaneKeeping-v0", dt=0.005, max_episode_steps=2000, terminate_on_violation=False,
                   printed_model=printed_model)
    worst = 0.0
    for seed in range(episodes):
        obs, _ = env.reset(seed=1000 + seed)
        while True:
            obs, _, terminated, truncated, _ = env.step(policy.predict(obs)[0])
            worst = max(worst, abs(float(obs[0])))
            if terminated or truncated:
                break
    return worst


def test_without_barrier_it_recovers_the_lqr_gain():
    env = data_env()
    model = env.unwrapped.model
    riccati = scipy.linalg.solve_continuous_are(model.A, model.B, 2.0 * np.eye(4), np.eye(1))
    lqr_gain = model.B.T @ riccati  # u = -K x
    learner, result = learn(seed=0, gamma=None)
    assert result.converged and result.iterations <= 10
    error = np.abs(learner.P + lqr_gain).max()
    assert error <= 1e-3 * np.abs(lqr_gain).max(), (learner.P, -lqr_gain)
    # the critic's quadratic part is the Riccati solution (Phi = [x1^2, ..., x3 x4, x1 - y_max, x1^4])
    W = learner.W
    assert W[:4] == pytest.approx(np.diag(riccati), rel=2e-3)
    assert W[4] == pytest.approx(2 * riccati[0, 1], rel=2e-3, abs=1e-3)


def test_with_barrier_the_learned_policy_stays_in_the_lane_and_without_it_does_not():
    """Fig. 2.1 on the thesis' printed model: 6 data seeds x 5 closed-loop episodes each way."""
    seeds = range(6)
    with_barrier = [worst_lateral_displacement(learn(seed, (0.95, 2.0), True)[0], True) for seed in seeds]
    plain = [worst_lateral_displacement(learn(seed, None, True)[0], True) for seed in seeds]
    assert max(with_barrier) < 0.45, with_barrier
    assert min(plain) > 0.45, plain


def test_on_the_reference_model_the_barrier_halves_the_excursion():
    """With yaw damping the plain policy stays inside too (max |y| 0.42 m measured); the barrier's is smaller."""
    with_barrier = max(worst_lateral_displacement(learn(seed, (0.95, 2.0))[0]) for seed in range(3))
    plain = min(worst_lateral_displacement(learn(seed, None)[0]) for seed in range(3))
    assert with_barrier < 0.6 * plain and plain < 0.45


def test_learner_and_behaviour_keep_the_data_safe():
    env = data_env()
    learner = SafeOffPolicyRL(env)
    data = learner.collect(behaviour_for(env), intervals=200, seed=3, episode_intervals=100)
    assert 0 < data.min_barrier < 0.15  # near the edges (Remark 2.12), never across them
    assert np.abs(data.states[:, 0]).max() <= 0.45


def test_too_little_data_raises():
    env = data_env()
    learner = SafeOffPolicyRL(env)
    data = learner.collect(behaviour_for(env), intervals=16, seed=0)
    with pytest.raises(InsufficientDataError, match=r"\(2.44\) needs N > l_Phi \+ m l_Psi = 16"):
        learner.fit(data)


def test_rank_deficient_data_raise():
    env = data_env()
    duplicated = lambda x: np.array([x[0] ** 2, x[0] ** 2, x[1] ** 2, x[2] ** 2, x[3] ** 2])  # noqa: E731
    learner = SafeOffPolicyRL(env, critic_basis=duplicated)
    data = learner.collect(behaviour_for(env), intervals=100, seed=0)
    with pytest.raises(InsufficientDataError, match="rank"):
        learner.fit(data)


def test_unexcited_basis_raises():
    env = data_env()
    learner = SafeOffPolicyRL(env, critic_basis=lambda x: np.array([x[0] ** 2, 1.0, x[1] ** 2]))
    data = learner.collect(behaviour_for(env), intervals=100, seed=0)
    with pytest.raises(InsufficientDataError, match=r"never vary"):
        learner.fit(data)


def test_no_convergence_is_an_error_not_a_policy():
    env = data_env()
    learner = SafeOffPolicyRL(env, max_iterations=2, tolerance=1e-12)
    data = learner.collect(behaviour_for(env), intervals=100, seed=0)
    before = learner.P.copy()
    with pytest.raises(NotConvergedError, match="did not converge in 2 iterations") as caught:
        learner.fit(data)
    assert caught.value.result.iterations == 2
    np.testing.assert_array_equal(learner.P, before)


def test_predict_is_clipped_and_in_the_action_dtype():
    env = data_env()
    learner = SafeOffPolicyRL(env, initial_actor=[[-100.0, 0.0, 0.0, 0.0]])
    action, _ = learner.predict(np.array([1.0, 0, 0, 0], dtype=np.float32))
    assert action.dtype == np.float32 and action.shape == (1,) and action[0] == pytest.approx(-0.1)
    batch, _ = learner.predict(np.zeros((3, 4)))
    assert batch.shape == (3, 1)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"gamma": -1.0}, "gamma must be"),
        ({"R": -1.0}, "R must be positive definite"),
        ({"interval_steps": 0}, "interval_steps must be an integer >= 1"),
        ({"initial_actor": [[1.0, 2.0]]}, r"initial_actor must have shape \(1, 4\)"),
        ({"cap": float("inf")}, "cap must be a finite number"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SafeOffPolicyRL(data_env(), **kwargs)
