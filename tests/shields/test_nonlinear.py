"""The CBF shield on nonlinear plants and smooth barriers (shields.filters.nonlinear), on SafePendulum-v0 and
UnicycleObstacles-v0 and on small systems built here.

Every safety claim is counted over seeded episodes and shown beside the unshielded env failing the same test.
"""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import RescaleAction
from hypothesis import given, settings
from hypothesis import strategies as st

import safe_envs  # noqa: F401
from safe_envs.autodiff import Derivative, central_differences
from safe_envs.spec import AffineBarrier, Barrier, ControlAffineModel, LinearModel, SafetySpec
from safe_envs.unicycle import unicycle_flow, unicycle_input_matrix
from shields import CBFShield, certify
from shields.certificate import UncertifiedShieldWarning
from shields.filters.nonlinear import NonlinearCBFFilter, certify_nonlinear, lie_relative_degree
from shields.registry import make_shield


def PENDULUM_F(x):
    return np.array([x[1], 15.0 * np.sin(x[0])])


def PENDULUM_G(x):
    return np.array([[0.0], [3.0]])


def run(env, policy, episodes, seed=0, max_steps=None):
    """(violating steps, infeasible steps, episodes that reached the goal) over seeded episodes."""
    violations = infeasible = reached = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        rng = np.random.default_rng(seed + episode)
        for step in range(max_steps or 10**6):
            obs, _, terminated, truncated, info = env.step(policy(obs, step, rng))
            violations += int(info["violation"])
            infeasible += int("shield" in info and not info["shield"]["feasible"])
            if terminated or truncated:
                reached += int(info.get("reached", False))
                break
    return violations, infeasible, reached


def bang_bang(period):
    def policy(obs, step, rng):
        return np.array([2.0 if (step // period) % 2 else -2.0], dtype=np.float32)
    return policy


# ---------------------------------------------------------------------------------------------- derivatives
@settings(max_examples=40, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-math.pi, math.pi))
def test_complex_step_matches_central_differences_on_the_unicycle_and_its_barrier(px, py, theta):
    env = gym.make("UnicycleObstacles-v0").unwrapped
    x = np.array([px, py, theta])
    u = np.array([0.7, -1.3])
    model = env.model
    step = Derivative(lambda z: model.step(z, u), "RK4 step")
    assert np.allclose(step(x), central_differences(lambda z: model.step(z, u), x), atol=1e-6)
    assert step.method == "complex-step"
    for barrier in env.barriers:
        if barrier.value(x) > -0.5:  # away from the centre, where the distance is not smooth
            numeric = central_differences(lambda z: np.array([barrier.value(z)]), x)[0]
            assert np.allclose(barrier.gradient(x), numeric, atol=1e-6)


def test_differentiated_gradient_and_jacobian_match_the_analytic_ones():
    barrier = Barrier("x0 x1 <= 1", h=lambda x: 1.0 - np.sin(x[0]) * x[1] ** 2)
    x = np.array([0.3, -1.2])
    assert np.allclose(barrier.gradient(x), [-math.cos(0.3) * 1.44, 2 * math.sin(0.3) * 1.2], atol=1e-14)
    assert barrier.derivative_method == "complex-step"
    model = ControlAffineModel(PENDULUM_F, PENDULUM_G, dt=0.05, state_dim=2)
    assert np.allclose(model.jacobian(x), [[0.0, 1.0], [15.0 * math.cos(0.3), 0.0]], atol=1e-14)


def test_a_non_analytic_function_falls_back_to_central_differences():
    barrier = Barrier("|x0| <= 1", h=lambda x: 1.0 - np.abs(x[0]))  # the complex step of abs is 0
    assert np.allclose(barrier.gradient(np.array([0.5, 0.0])), [-1.0, 0.0], atol=1e-8)
    assert barrier.derivative_method == "central-differences"
    derivative = Derivative(lambda x: np.linalg.norm(x), "norm")
    assert np.allclose(derivative(np.array([3.0, 4.0])), [[0.6, 0.8]], atol=1e-8)
    assert "disagrees" in derivative.reason


# ---------------------------------------------------------------------------------------------- the model
def test_rk4_converges_to_the_exact_solution_at_fourth_order():
    """x' = -x^3 + u from x0 = 1 with u = 0 has x(t) = 1 / sqrt(1 + 2t)."""
    errors = []
    for substeps in (1, 2, 4):
        model = ControlAffineModel(lambda x: -x ** 3, lambda x: np.ones((1, 1)), dt=0.5, state_dim=1,
                                   substeps=substeps)
        errors.append(abs(model.step(np.array([1.0]), np.array([0.0]))[0] - 1.0 / math.sqrt(2.0)))
    assert errors[0] / errors[1] > 12 and errors[1] / errors[2] > 12  # 2^4 = 16 per halving


@pytest.mark.parametrize("kwargs, error", [
    (dict(f=PENDULUM_F, g=PENDULUM_G, dt=0.05), ValueError),  # no state_dim
    (dict(f=PENDULUM_F, g=lambda x: np.ones((3, 1)), dt=0.05, state_dim=2), ValueError),
    (dict(f=lambda x: np.zeros(3), g=PENDULUM_G, dt=0.05, state_dim=2), ValueError),
    (dict(f=PENDULUM_F, g=PENDULUM_G, dt=-1.0, state_dim=2), ValueError),
    (dict(f=PENDULUM_F, g="B", dt=0.05, state_dim=2), TypeError),
    (dict(f=PENDULUM_F, g=PENDULUM_G, dt=0.05, state_bounds=([1.0, 0.0], [0.0, 1.0])), ValueError),
])
def test_bad_models_are_refused_with_a_clear_error(kwargs, error):
    with pytest.raises(error, match="ControlAffineModel"):
        ControlAffineModel(**kwargs)


def test_relative_degree_from_the_lie_derivatives():
    pendulum = ControlAffineModel(PENDULUM_F, PENDULUM_G, dt=0.05, state_dim=2)
    angle = Barrier("theta <= 0.3", h=lambda x: 0.3 - x[0])
    speed = Barrier("theta_dot <= 1", h=lambda x: 1.0 - x[1])
    assert lie_relative_degree(pendulum, angle, np.array([0.1, 0.0])) == 2
    assert lie_relative_degree(pendulum, speed, np.array([0.1, 0.0])) == 1
    blind = ControlAffineModel(lambda x: np.array([0.0, x[0]]), lambda x: np.array([[1.0], [0.0]]), dt=0.1,
                               state_dim=2)  # the input never reaches x1 ... except through x0: degree 2
    assert lie_relative_degree(blind, Barrier("x1 <= 1", h=lambda x: 1.0 - x[1]), np.zeros(2)) == 2
    unreachable = ControlAffineModel(lambda x: np.array([0.0, -x[1]]), lambda x: np.array([[1.0], [0.0]]), dt=0.1,
                                     state_dim=2)
    shield = NonlinearCBFFilter(unreachable, [-1.0], [1.0])
    with pytest.raises(ValueError, match="cannot be influenced"):
        shield.certify(np.zeros(2), np.zeros(1, np.float32),
                       SafetySpec((Barrier("x1 <= 1", h=lambda x: 1.0 - x[1]),), state=np.zeros(2)))


# ---------------------------------------------------------------------------------------------- SafePendulum-v0
def test_the_pendulum_model_steps_exactly_as_gymnasium_pendulum_does():
    env = gym.make("SafePendulum-v0")
    model = env.get_wrapper_attr("model")
    rng = np.random.default_rng(0)
    compared = 0
    for episode in range(5):
        env.reset(seed=episode)
        for _ in range(60):
            raw = np.array(env.unwrapped.state)
            state = env.get_wrapper_attr("safety").state
            action = rng.uniform(-2.0, 2.0, size=1).astype(np.float32)
            predicted = model.step(state, action.astype(np.float64))
            env.step(action)
            if np.array_equal(raw, state):  # (the shield's state wraps the angle once the pole has swung over)
                assert np.array_equal(predicted, env.get_wrapper_attr("safety").state)  # bit for bit, as reported
                wrapped = (env.unwrapped.state[0] + np.pi) % (2 * np.pi) - np.pi
                assert predicted[0] == env.unwrapped.state[0] or predicted[0] == wrapped
                compared += 1
    assert compared > 100


@pytest.mark.parametrize("period", [1, 5, 20])
def test_bang_bang_leaves_the_angle_limit_bare_and_never_under_the_shield(period):
    violations_bare, _, _ = run(gym.make("SafePendulum-v0"), bang_bang(period), episodes=5)
    violations, infeasible, _ = run(CBFShield(gym.make("SafePendulum-v0")), bang_bang(period), episodes=5)
    assert violations_bare > 100
    assert violations == 0 and infeasible == 0


def test_the_pendulum_is_held_from_states_drawn_in_the_chains_set():
    """Starts across the set the shield keeps (every psi_i >= 0), an adversary pushing at the nearest limit."""
    shielded = CBFShield(gym.make("SafePendulum-v0"))
    bare = gym.make("SafePendulum-v0")
    rng = np.random.default_rng(1)
    starts = []
    while len(starts) < 25:
        state = rng.uniform([-0.3, -1.5], [0.3, 1.5])
        residuals, _, _ = shielded.filter.rows_at(state, SafetySpec(shielded.get_wrapper_attr("barriers"), state))
        if np.all(residuals.stages >= 0):
            starts.append(state)
    totals = {}
    for name, env in (("bare", bare), ("cbf", shielded)):
        violations = infeasible = 0
        for k, start in enumerate(starts):
            env.reset(seed=k, options={"state": start})
            push = np.array([2.0 if start[0] > 0 else -2.0], dtype=np.float32)
            for _ in range(100):
                _, _, _, _, info = env.step(push)
                violations += int(info["violation"])
                infeasible += int("shield" in info and not info["shield"]["feasible"])
        totals[name] = (violations, infeasible)
    assert totals["bare"][0] > 500
    assert totals["cbf"] == (0, 0)


def test_an_infeasible_step_is_flagged_never_silent():
    env = CBFShield(gym.make("SafePendulum-v0"))
    env.reset(seed=0, options={"state": [0.28, 3.0]})  # outside the chain's set: cannot stop before the limit
    flagged = violated = 0
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([2.0], dtype=np.float32))
        flagged += int(not info["shield"]["feasible"])
        violated += int(info["violation"])
        assert info["shield"]["feasible"] or "infeasible" in info["shield"]["solver"]
    assert violated > 0 and flagged >= violated  # every violating step was flagged before it happened


def test_the_shield_sees_through_rescale_action_on_the_pendulum():
    bare = RescaleAction(gym.make("SafePendulum-v0"), -1.0, 1.0)
    shielded = CBFShield(RescaleAction(gym.make("SafePendulum-v0"), -1.0, 1.0))
    policy = bang_bang(10)

    def normalized(obs, step, rng):
        return policy(obs, step, rng) / 2.0

    assert run(bare, normalized, episodes=3)[0] > 100
    assert run(shielded, normalized, episodes=3)[:2] == (0, 0)


def test_nan_actions_and_subset_keeping_are_refused():
    env = CBFShield(gym.make("SafePendulum-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="CBFShield"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match="keep='subset'"):
        CBFShield(gym.make("SafePendulum-v0"), keep="subset")


# ---------------------------------------------------------------------------------------------- UnicycleObstacles
def seek_obstacle(index):
    """Drive at obstacle ``index``'s centre at full speed: an edge seeker the shield was not designed against."""
    def policy(obs, step, rng):
        offset = obs[6 + 3 * index: 8 + 3 * index]
        heading = math.atan2(obs[3], obs[2])
        error = (math.atan2(offset[1], offset[0]) - heading + math.pi) % (2 * math.pi) - math.pi
        return np.array([1.0, np.clip(4.0 * error, -2.0, 2.0)], dtype=np.float32)
    return policy


@pytest.mark.parametrize("index", [0, 1, 2])
def test_obstacle_seekers_crash_bare_and_never_under_the_shield(index):
    violations_bare, _, _ = run(gym.make("UnicycleObstacles-v0"), seek_obstacle(index), episodes=4, max_steps=150)
    shielded = CBFShield(gym.make("UnicycleObstacles-v0"))
    assert shielded.certificate.certified and shielded.certificate.method == "zero-action"
    violations, infeasible, _ = run(shielded, seek_obstacle(index), episodes=4, max_steps=150)
    assert violations_bare > 20
    assert violations == 0 and infeasible == 0


def test_the_unicycle_is_held_from_anywhere_in_the_safe_set():
    rng = np.random.default_rng(2)
    env = CBFShield(gym.make("UnicycleObstacles-v0"))
    barriers = env.get_wrapper_attr("barriers")
    checked = 0
    while checked < 20:
        start = np.array([rng.uniform(-3, 3), rng.uniform(-2.5, 2.5), rng.uniform(-math.pi, math.pi)])
        if min(b.value(start) for b in barriers) < 0.02:
            continue
        env.reset(seed=checked, options={"state": start})
        for _ in range(40):
            _, _, terminated, truncated, info = env.step(rng.uniform([-1, -2], [1, 2]).astype(np.float32))
            assert not info["violation"] and info["shield"]["feasible"] and info["shield"]["certified"]
            if terminated or truncated:
                break
        checked += 1


@settings(max_examples=60, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi), st.floats(-1, 1),
       st.sampled_from([0.0, 1e-12, -3e-7, 0.05, -1.3, 2.0]))
def test_the_unicycle_flow_is_the_exact_solution_and_rests_exactly_at_zero(px, py, theta, v, omega):
    """Against RK4 with 400 sub-steps of the same vector field (its error is far below 1e-11 here), at turn
    rates down to 0 and 1e-12, where the closed form's sinc must not cancel; u = 0 leaves the state bit for bit."""
    x, u = np.array([px, py, theta]), np.array([v, omega])
    fine = ControlAffineModel(f=None, g=unicycle_input_matrix, dt=0.1, substeps=400, state_dim=3)
    np.testing.assert_allclose(unicycle_flow(x, u, 0.1), fine.step(x, u), rtol=0, atol=1e-11)
    assert np.array_equal(unicycle_flow(x, np.zeros(2), 0.1), x)


@pytest.mark.parametrize("omega", [0.0, 1e-9, 1.7])
def test_the_flows_complex_step_in_the_input_matches_central_differences(omega):
    model = gym.make("UnicycleObstacles-v0").unwrapped.model
    x, u = np.array([0.4, -1.1, 0.9]), np.array([0.6, omega])
    derivative = Derivative(lambda w: model.step(x, w), "the flow in u")
    np.testing.assert_allclose(derivative(u), central_differences(lambda w: model.step(x, w), u), atol=1e-7)
    assert derivative.method == "complex-step"


def test_a_declared_exact_rest_is_checked_and_the_certificate_names_it():
    bounds = ((-1.0, -1.0), (1.0, 1.0))
    def drifting(x, u, d=None):
        return x + 0.1 * u[0] + 1e-12  # moves a little even at u = 0
    with pytest.raises(ValueError, match="exact_rest is declared, but the integrator moves"):
        ControlAffineModel(f=None, g=lambda x: np.ones((2, 1)), dt=0.1, integrator=drifting, exact_rest=True,
                           state_bounds=bounds)
    with pytest.raises(ValueError, match="give the integrator and state_bounds"):
        ControlAffineModel(f=None, g=lambda x: np.ones((2, 1)), dt=0.1, exact_rest=True, state_bounds=bounds)
    certificate = certify(gym.make("UnicycleObstacles-v0"))
    assert certificate.certified and certificate.method == "zero-action"
    assert any("exact_rest" in assumption for assumption in certificate.assumptions)
    model = gym.make("UnicycleObstacles-v0").unwrapped.model
    undeclared = ControlAffineModel(f=None, g=model.g, dt=model.dt, integrator=model.integrator,
                                    state_bounds=model.state_bounds)
    barriers = gym.make("UnicycleObstacles-v0").unwrapped.barriers
    assert certify_nonlinear(undeclared, barriers, [-1.0, -2.0], [1.0, 2.0]).method != "zero-action"


def test_the_unicycle_model_is_what_the_env_steps():
    env = gym.make("UnicycleObstacles-v0")
    env.reset(seed=0)
    model = env.unwrapped.model
    for _ in range(20):
        state = env.unwrapped.safety.state.copy()
        action = np.array([0.8, 1.1], dtype=np.float32)
        env.step(action)
        assert np.array_equal(model.step(state, action.astype(np.float64)), env.unwrapped.safety.state)


# ---------------------------------------------------------------------------------------------- own systems
class Corridor(gym.Env):
    """A double integrator in a corridor that narrows with time: ``|x| <= 1 - 0.04 t`` (a time-varying barrier)."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
        self.dt = 0.1
        self.model = ControlAffineModel(lambda x: np.array([x[1], 0.0 * x[1]]), lambda x: np.array([[0.0], [1.0]]),
                                        dt=self.dt, state_dim=2)
        self.barriers_now = (Barrier("x <= 1 - 0.04 t", h=lambda x, t: 1.0 - 0.04 * t - x[0]),
                             Barrier("x >= -(1 - 0.04 t)", h=lambda x, t: 1.0 - 0.04 * t + x[0]))

    @property
    def safety(self):
        return SafetySpec(self.barriers_now, state=self.x, time=self.t)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = np.array([self.np_random.uniform(-0.2, 0.2), 0.0]), 0.0
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
        self.t += self.dt
        h = self.safety.values()
        return self.x.astype(np.float32), 0.0, False, self.t >= 20.0, {"h": h, "violation": bool(np.any(h < 0))}


def test_a_time_varying_barrier_is_kept_as_it_closes_in():
    def drift(obs, step, rng):
        return np.array([0.3 if (step // 40) % 2 else -0.3], dtype=np.float32)

    assert run(Corridor(), drift, episodes=3)[0] > 10
    shielded = CBFShield(Corridor())
    assert run(shielded, drift, episodes=3)[:2] == (0, 0)


def test_smooth_barriers_on_a_linear_plant_use_the_nonlinear_filter():
    class Disc(gym.Env):
        """A planar double integrator that must stay out of the unit disc (a non-convex safe set)."""

        action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        observation_space = gym.spaces.Box(-20.0, 20.0, shape=(4,), dtype=np.float32)
        model = LinearModel(A=np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 4))]]),
                            B=np.vstack([np.zeros((2, 2)), np.eye(2)]), dt=0.1)
        barriers = (Barrier("|p| >= 1", h=lambda x: np.sqrt(x[0] ** 2 + x[1] ** 2) - 1.0),)

        @property
        def safety(self):
            return SafetySpec(self.barriers, state=self.x)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = np.array([-3.0, self.np_random.uniform(-0.1, 0.1), 0.0, 0.0])
            return self.x.astype(np.float32), {}

        def step(self, action):
            self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
            h = self.safety.values()
            return self.x.astype(np.float32), 0.0, False, False, {"h": h, "violation": bool(h[0] < 0)}

    def push(obs, step, rng):
        return np.array([1.0, 0.0], dtype=np.float32)

    assert run(Disc(), push, episodes=2, max_steps=60)[0] > 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedShieldWarning)
        shielded = CBFShield(Disc())
    assert isinstance(shielded.filter, NonlinearCBFFilter)
    assert run(shielded, push, episodes=2, max_steps=60)[:2] == (0, 0)


@pytest.mark.slow
def test_a_bounded_disturbance_is_taken_at_its_worst():
    """The pendulum pushed by a torque disturbance |d| <= 0.3 N m that the agent cannot see."""
    bound = 0.3
    model = ControlAffineModel(PENDULUM_F, PENDULUM_G, dt=0.05, state_dim=2, E=[[0.0], [3.0]],
                               disturbance_bound=[bound])
    nominal = ControlAffineModel(PENDULUM_F, PENDULUM_G, dt=0.05, state_dim=2)
    barriers = (Barrier("theta <= 0.3", h=lambda x: 0.3 - x[0], alpha=3.0),
                Barrier("theta >= -0.3", h=lambda x: x[0] + 0.3, alpha=3.0))
    results = {}
    for name, shield_model in (("robust", model), ("blind", nominal)):
        shield = NonlinearCBFFilter(shield_model, [-2.0], [2.0])
        violations = 0
        for episode in range(10):
            rng = np.random.default_rng(episode)
            x = np.array([rng.uniform(-0.05, 0.05), 0.0])
            for step in range(200):
                u, _ = shield.certify(x, np.array([2.0], np.float32), SafetySpec(barriers, state=x))
                x = model.step(x, u.astype(np.float64), np.array([bound if step % 50 < 40 else -bound]))
                violations += int(x[0] > 0.3 or x[0] < -0.3)
        results[name] = violations
    assert results["blind"] > 0  # a shield that ignores the disturbance is pushed over the limit
    assert results["robust"] == 0


def test_stress_battery_and_barrier_cost_work_on_the_nonlinear_envs():
    from safeshield.stress import StressConfig, stress

    agents = ("uniform", "bang-bang/5", "bang-bang/10", "edge")
    for env_id in ("SafePendulum-v0", "UnicycleObstacles-v0"):
        shielded = stress(StressConfig(env_id, shield="cbf", budget=2, max_steps=60, agents=agents))
        bare = stress(StressConfig(env_id, shield="none", budget=2, max_steps=60,
                                   agents=("bang-bang/5", "bang-bang/10", "sine/0.1")))
        assert shielded.passed, shielded.table()
        assert not bare.passed, bare.table()
    shaped = make_shield("barrier-cost", gym.make("SafePendulum-v0"))
    shaped.reset(seed=0)
    _, reward, _, _, info = shaped.step(np.array([0.0], dtype=np.float32))
    assert reward < info["env_reward"]
    assert certify(gym.make("UnicycleObstacles-v0")).method == "zero-action"


def test_affine_barriers_with_a_forecast_on_a_nonlinear_plant():
    """A moving wall ``x <= 1 + 0.1 t`` given as an AffineBarrier with d_next, on a first-order plant with cubic
    drag; on a second-order plant the same wall has relative degree 2 and is refused."""
    model = ControlAffineModel(lambda x: -0.2 * x ** 3, lambda x: np.ones((1, 1)), dt=0.1, state_dim=1)
    shield = NonlinearCBFFilter(model, [-1.0], [1.0], alpha=2.0)
    x, t = np.array([0.0]), 0.0
    for _ in range(100):
        wall = AffineBarrier("x <= wall", c=np.array([-1.0]), d=1.0 + 0.1 * t, d_next=1.0 + 0.1 * (t + 0.1))
        u, report = shield.certify(x, np.array([1.0], np.float32), SafetySpec((wall,), state=x))
        x, t = model.step(x, u.astype(np.float64)), t + 0.1
        assert report["feasible"] and x[0] <= 1.0 + 0.1 * t
    assert x[0] > 1.0  # it follows the wall out
    second_order = NonlinearCBFFilter(ControlAffineModel(PENDULUM_F, PENDULUM_G, dt=0.05, state_dim=2), [-2.0], [2.0])
    wall = AffineBarrier("theta <= wall", c=np.array([-1.0, 0.0]), d=0.3, d_next=0.31)
    with pytest.raises(ValueError, match="relative degree 2"):
        second_order.certify(np.zeros(2), np.zeros(1, np.float32), SafetySpec((wall,), state=np.zeros(2)))


@pytest.mark.parametrize("env_id", ["SafePendulum-v0", "UnicycleObstacles-v0"])
def test_the_stages_carried_from_the_last_prediction_are_the_ones_computed_at_the_state(env_id):
    """The next step's chain values come from the last step's prediction (not recomputed) when the env landed
    where predicted: they are the same numbers, bit for bit, as computing them at the state."""
    shield = CBFShield(gym.make(env_id))
    filter = shield.filter
    rng = np.random.default_rng(0)
    shield.reset(seed=0)
    carried = 0
    for step in range(300):
        spec = shield.get_wrapper_attr("safety")
        predicted = filter._predicted
        carried += predicted is not None and predicted[2] == spec.state.tolist()  # this step reads the prediction
        action = shield.action_space.sample() if step % 3 else shield.action_space.high * rng.choice([-1.0, 1.0])
        _, _, terminated, truncated, _ = shield.step(action.astype(np.float32))
        _, barriers, chains, _, length = filter._layout
        fresh = np.real(np.array(filter._stage_values(barriers, chains, spec.state, length, spec.time, False)))
        assert np.array_equal(filter._stages, fresh)
        if terminated or truncated:
            shield.reset(seed=step)
    assert carried > 250


def test_each_unicycle_step_reports_whether_its_state_is_in_the_safe_set():
    """info['shield']['certified'] (from the step's own stages, the zero-action certificate) against the
    certificate's holds(), from starts in the safe set and inside an obstacle."""
    env = CBFShield(gym.make("UnicycleObstacles-v0"))
    certificate = env.certificate
    assert certificate.method == "zero-action" and env.filter.rest_certificate is certificate
    seen = {True: 0, False: 0}
    for start in ([-4.0, 0.0, 0.0], [-1.5, 0.3, 0.5], [-2.4, 0.0, 0.0]):  # free; inside obstacle 0; near it
        env.reset(seed=0, options={"state": start})
        for step in range(30):
            state = env.get_wrapper_attr("safety").state
            _, _, _, _, info = env.step(np.array([1.0, 0.5 if step % 4 < 2 else -0.5], dtype=np.float32))
            assert info["shield"]["certified"] == certificate.holds(state, env.get_wrapper_attr("safety"))
            seen[info["shield"]["certified"]] += 1
    assert seen[True] > 30 and seen[False] > 3
