"""The plants step exactly: ZOH against expm and a fine RK4, the step cost against quadrature."""

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

from agents import LQR
from safe_envs.base import QuadraticStepCost
from safe_envs.lane_keeping import LaneKeepingParams, lane_keeping_matrices
from safe_envs.spec import LinearModel


def rk4(f, x, duration, substeps=2000):
    h = duration / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + h * k1 / 2)
        k3 = f(x + h * k2 / 2)
        k4 = f(x + h * k3)
        x = x + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
    return x


@pytest.mark.parametrize("env_id", ["LaneKeeping-v0", "LinearExploration-v0", "UrbanCrossing-v0", "MultiRobotSwap-v0"])
def test_model_zoh_matches_expm_and_rk4(env_id):
    model = gym.make(env_id).unwrapped.model
    n, m = model.B.shape
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=n), rng.normal(size=m)
    d = rng.normal(size=model.E.shape[1])
    Ad = scipy.linalg.expm(model.A * model.dt)
    np.testing.assert_allclose(model.Ad, Ad, rtol=1e-12, atol=1e-14)
    exact = rk4(lambda z: model.A @ z + model.B @ u + model.E @ d, x, model.dt)
    np.testing.assert_allclose(model.step(x, u, d), exact, rtol=1e-9, atol=1e-11)


def test_env_step_is_the_model_step_with_the_scheduled_disturbance():
    env = gym.make("LaneKeeping-v0", disturbance_schedule=((0.0, 0.05),))
    env.reset(seed=1)
    base = env.unwrapped
    x0 = base.safety.state.copy()
    u = np.array([0.02])
    env.step(u.astype(np.float32))
    def f(z):
        return (
            base.model.A @ z + base.model.B @ np.array([np.float32(0.02)], dtype=np.float64) + base.model.E[:, 0] * 0.05
        )

    np.testing.assert_allclose(base.safety.state, rk4(f, x0, base.dt), rtol=1e-9, atol=1e-11)


def test_step_cost_is_the_integral_of_the_running_cost():
    A, B, E = lane_keeping_matrices(LaneKeepingParams())
    Q, R, dt = 2 * np.eye(4), np.eye(1), 0.05
    cost = QuadraticStepCost(A, B, E, Q, R, dt)
    x, u, d = np.array([0.1, -0.2, 0.01, 0.03]), np.array([0.04]), np.array([0.1])
    ts = np.linspace(0, dt, 4001)
    model = LinearModel(A=A, B=B, E=E, dt=dt)
    values = []
    for t in ts:
        xt = LinearModel(A=A, B=B, E=E, dt=t).step(x, u, d) if t > 0 else x
        values.append(xt @ Q @ xt + u @ R @ u)
    integral = scipy.integrate.simpson(values, x=ts)
    assert cost(x, u, d) == pytest.approx(integral, rel=1e-8)
    assert model.dt == dt


@pytest.mark.parametrize("env_id", ["LaneKeeping-v0", "LinearExploration-v0"])
def test_the_envs_step_is_the_models_step_and_cost_bit_for_bit(env_id):
    """The env's ZOHStep (one buffer, two products) is LinearModel.step and QuadraticStepCost bit for bit, and the
    model's one product is Ad x + Bd u + Ed d to rounding."""
    env = gym.make(env_id)
    env.reset(seed=3)
    base = env.unwrapped
    model, rng = base.model, np.random.default_rng(3)
    p = model.Ed.shape[1]
    for _ in range(200):
        x = rng.normal(size=model.state_dim) * 10.0 ** rng.integers(-3, 3)
        u = rng.uniform(-1.0, 1.0, size=model.action_dim)
        d = rng.normal(size=p) if p else None
        x_next, cost = base._zoh(x, u, d)
        assert x_next.tobytes() == model.step(x, u, d).tobytes()
        assert cost == base._cost(x, u, d)
        three = model.Ad @ x + model.Bd @ u + (model.Ed @ d if p else 0.0)
        np.testing.assert_allclose(x_next, three, rtol=1e-13, atol=1e-15)
    if p:  # d omitted is zero, in the model and in the env's step
        assert base._zoh(x, u)[0].tobytes() == model.step(x, u, np.zeros(p)).tobytes() == model.step(x, u).tobytes()


def test_printed_model_has_no_yaw_damping_and_default_has():
    printed, _, _ = lane_keeping_matrices(LaneKeepingParams(printed_model=True))
    standard, _, _ = lane_keeping_matrices(LaneKeepingParams())
    p = LaneKeepingParams()
    assert printed[3, 3] == 0.0
    assert standard[3, 3] == pytest.approx(-(p.a**2 * p.Cf + p.b**2 * p.Cr) / (p.Iz * p.v0))
    np.testing.assert_array_equal(np.delete(printed.ravel(), 15), np.delete(standard.ravel(), 15))


def test_lane_keeping_disturbance_steps_as_scheduled():
    env = gym.make("LaneKeeping-v0")
    lqr = LQR.from_env(env)
    obs, _ = env.reset(seed=0)
    seen = []
    for _ in range(80):
        obs, _, terminated, _, info = env.step(lqr.predict(obs)[0])
        seen.append((info["t"], info["disturbance"]))
        if terminated:
            break
    before = [d for t, d in seen if t < 3.0 - 1e-9]
    after = [d for t, d in seen if t >= 3.0 - 1e-9]
    assert set(before) == {0.0} and set(after) == {0.1}
