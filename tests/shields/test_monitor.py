"""The model monitor: a shield checks the states it is told against its model, and says when they disagree.

Two faults a shield's maths cannot see, each from a wrapper of the kind a user writes: a frozen sensor (``safety``
keeps reporting the reset state) and a wrong model (a declared input gain three times the plant's). Under them the
shield is fooled and the env violates; every violating step must then be reported ``certified=False`` with
``model_mismatch=True``. On the unfaulted envs the monitor must stay silent (no false alarm).
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import LinearModel, SafetySpec
from shields import ARCBFShield, CBFShield, InfoGapCBFShield, LZCBFShield, ModelMismatchWarning, VectorCBFShield
from shields.monitor import ControlAffineMonitor, LinearMonitor, RobustMonitor, linear_monitor

EPISODES = 10


class FrozenSensor(gym.Wrapper):
    """``safety`` reports the state of the last reset, whatever the env does since (a stale sensor)."""

    def reset(self, **kwargs):
        result = self.env.reset(**kwargs)
        self._frozen = self.env.get_wrapper_attr("safety")
        return result

    @property
    def safety(self) -> SafetySpec:
        live = self.env.get_wrapper_attr("safety")
        return SafetySpec(barriers=live.barriers, state=self._frozen.state)


class WrongModel(gym.Wrapper):
    """Declares the plant's model with its input matrix scaled (a wrong model the user supplies)."""

    def __init__(self, env, gain=3.0):
        super().__init__(env)
        true = env.get_wrapper_attr("model")
        self.model = LinearModel(A=true.A, B=gain * true.B, dt=true.dt)


def bang_bang(env, rng, period=5):
    high = env.action_space.high

    def policy(step):
        if step % period == 0:
            policy.signs = rng.choice([-1.0, 1.0], size=high.shape)
        return (policy.signs * high).astype(env.action_space.dtype)

    return policy


def run(env, episodes=EPISODES, steps=200):
    """Every step's (violation, report) over seeded bang-bang episodes."""
    records = []
    for seed in range(episodes):
        env.reset(seed=seed)
        policy = bang_bang(env, np.random.default_rng(seed))
        for step in range(steps):
            _, _, terminated, truncated, info = env.step(policy(step))
            records.append((bool(info["violation"]), info.get("shield")))
            if terminated or truncated:
                break
    return records


@pytest.mark.parametrize("fault", [FrozenSensor, WrongModel], ids=["frozen sensor", "input gain x3"])
def test_under_a_fault_every_violating_step_is_flagged_not_certified(fault):
    bare = run(fault(gym.make("LinearExploration-v0")))
    assert sum(violated for violated, _ in bare) > 0  # the battery's agent breaks the box without a shield
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        shield = CBFShield(fault(gym.make("LinearExploration-v0")))
        records = run(shield)
    violating = [report for violated, report in records if violated]
    assert violating, "the fault fools the shield: it should violate (else the test shows nothing)"
    silent = [report for report in violating if report["certified"] or not report["model_mismatch"]]
    assert not silent, f"{len(silent)} of {len(violating)} violating steps reported certified or no mismatch"
    assert records[-1][1]["model_mismatches"] > 0
    mismatch_warnings = [w for w in caught if issubclass(w.category, ModelMismatchWarning)]
    assert 1 <= len(mismatch_warnings) <= EPISODES  # once per episode at most
    assert "residual" in str(mismatch_warnings[0].message) and "predicted" in str(mismatch_warnings[0].message)


@pytest.mark.parametrize("env_id, kwargs, shield", [
    ("LinearExploration-v0", {}, CBFShield),
    ("LinearExploration-v0", {}, ARCBFShield),
    ("LaneKeeping-v0", {"terminate_on_violation": False}, CBFShield),
    ("UrbanCrossing-v0", {"scenario": 1}, CBFShield),
    ("UrbanCrossing-v0", {"scenario": 3}, LZCBFShield),
    ("MultiRobotSwap-v0", {}, CBFShield),
    ("MultiRobotSwap-v0", {}, InfoGapCBFShield),
    ("SafePendulum-v0", {}, CBFShield),
    ("UnicycleObstacles-v0", {}, CBFShield),
    pytest.param("HighwayIntersection-v0", {}, LZCBFShield,  # within the env's declared model_error (slow: 7 s)
                 marks=pytest.mark.slow),
])
def test_no_false_alarm_on_the_unfaulted_envs(env_id, kwargs, shield):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = shield(gym.make(env_id, **kwargs))
    assert env.monitor is not None
    reports = [report for _, report in run(env, episodes=3)]
    assert all(report["model_residual"] <= 1.0 for report in reports)
    assert reports[-1]["model_mismatches"] == 0


class PushOnce(gym.Wrapper):
    """Moves the box's state by ``push`` within the step ``at`` (unmodelled dynamics, once)."""

    def __init__(self, env, at, push):
        super().__init__(env)
        self.at, self.push, self.steps = at, np.asarray(push, dtype=np.float64), 0

    def step(self, action):
        result = self.env.step(action)
        if self.steps == self.at:
            self.env.unwrapped._x = self.env.unwrapped._x + self.push
        self.steps += 1
        return result


def test_a_mismatch_is_held_until_a_step_agrees_again():
    """The pushed step is a mismatch; the step after it is uncertified though it agrees; then certified again."""
    env = CBFShield(PushOnce(gym.make("LinearExploration-v0"), at=1, push=[0.05, 0.0]))
    env.reset(seed=0)
    flags = []
    for _ in range(4):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ModelMismatchWarning)
            report = env.step(np.zeros(1, dtype=np.float32))[4]["shield"]
        flags.append((report["model_mismatch"], report["certified"]))
    assert flags == [(False, True), (True, False), (False, False), (False, True)]


def disturbed_model():
    """A damped oscillator pushed by a disturbance of at most 0.2 on its velocity."""
    return LinearModel(A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], E=[[0.0], [1.0]], dt=0.1,
                       disturbance_bound=[0.2])


def test_the_monitors_predict_as_their_models_step():
    rng, model = np.random.default_rng(0), disturbed_model()
    monitor = LinearMonitor(model)
    for _ in range(50):
        x, u, d = rng.normal(size=2), rng.normal(size=1), rng.uniform(-0.2, 0.2, size=1)
        assert monitor.residual(x, u, model.step(x, u, d)) <= 1.0
        assert monitor.residual(x, u, model.step(x, u, 3.0 * np.sign(d) * 0.2)) > 1.0  # beyond the bound
    assert monitor.residual(x, u, np.array([np.nan, 0.0])) == np.inf
    prior = RobustMonitor(model.A, model.B, 0.05, model.dt)
    for _ in range(50):  # any plant of the box
        x, u = rng.normal(size=2), rng.normal(size=1)
        plant = LinearModel(A=model.A + rng.uniform(-0.05, 0.05, (2, 2)), B=model.B + rng.uniform(-0.05, 0.05, (2, 1)),
                            dt=model.dt)
        assert prior.residual(x, u, plant.step(x, u)) <= 1.0
    pendulum = gym.make("SafePendulum-v0")
    nonlinear = ControlAffineMonitor(pendulum.get_wrapper_attr("model"))
    assert nonlinear.residual(np.array([0.1, 0.0]), np.array([1.0]), np.array([0.1, 0.0])) > 1.0


def test_the_vector_shield_monitors_every_sub_env_and_flags_a_wrong_model():
    envs = VectorCBFShield(gym.make_vec("LinearExploration-v0", 4, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        info = envs.step(rng.uniform(-5, 5, size=(4, 1)).astype(np.float32))[4]
        assert not info["shield"]["model_mismatch"].any()
    assert envs.monitor.counts.sum() == 0
    envs.monitor.monitor.model = WrongModel(gym.make("LinearExploration-v0")).model  # the shield told wrong
    info = envs.step(np.full((4, 1), 5.0, dtype=np.float32))[4]
    assert info["shield"]["model_mismatch"].all() and not info["shield"]["certified"].any()


def assert_fast_path_is_general(monitor, x, u, next_states):
    """``monitor.assess`` (its plain-float path) against ``ModelMonitor.assess`` (numpy): the same residual and
    informative flag, bit for bit."""
    from shields.monitor import ModelMonitor

    for next_state in next_states:
        fast, general = monitor.assess(x, u, next_state), ModelMonitor.assess(monitor, x, u, next_state)
        assert fast[1] == general[1]
        assert fast[0] == general[0] or (np.isinf(fast[0]) and np.isinf(general[0]))


def test_the_linear_monitors_plain_float_path_is_the_general_one():
    """LinearMonitor.assess in plain floats against ModelMonitor.assess in numpy: the same residuals, bit for bit."""
    rng, model = np.random.default_rng(0), disturbed_model()
    monitor = LinearMonitor(model)
    for _ in range(5000):
        x, u = rng.normal(size=2) * rng.choice([1e-6, 1.0, 1e6]), rng.normal(size=1)
        following = [model.step(x, u, rng.uniform(-0.5, 0.5, 1)), monitor.predict(x, u)[0], np.array([np.nan, 1.0])]
        assert_fast_path_is_general(monitor, x, u, following)


@pytest.mark.parametrize("env_id", ["SafePendulum-v0", "UnicycleObstacles-v0"])
def test_the_control_affine_monitors_plain_float_path_is_the_general_one(env_id):
    """ControlAffineMonitor.assess without a disturbance, in plain floats, against ModelMonitor.assess in numpy:
    the same residuals and informative flags, bit for bit, on 2000 draws each."""
    from shields.monitor import ControlAffineMonitor

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = CBFShield(gym.make(env_id)).filter.model
    monitor, rng = ControlAffineMonitor(model), np.random.default_rng(1)
    n, m = model.state_dim, model.action_dim
    for _ in range(2000):
        x, u = rng.uniform(-1, 1, n) * rng.choice([1e-6, 1.0, 3.0]), rng.uniform(-1, 1, m)
        assert_fast_path_is_general(monitor, x, u, (model.step(x, u), model.step(x, u) + rng.normal(size=n) * 1e-9,
                                                    x.copy(), np.full(n, np.nan)))


def test_an_envs_declared_model_error_widens_the_bound_and_a_bad_one_is_refused():
    """``model_error(x, u)`` (the env contract) adds to the half-widths; without it the highway's standstill (the
    double integrator reverses, highway-env stops the ego) is a mismatch, with it the same transition is within."""
    base = gym.make("HighwayIntersection-v0").unwrapped
    state, action = np.array([50.0, 0.5]), np.array([-5.0])
    travel, speed = base._ego_travel(0.5, -5.0)
    reported = np.array([50.0 + travel, speed])
    assert linear_monitor(base.model).residual(state, action, reported) > 1e6
    declared = linear_monitor(base.model, base.model_error)
    assert declared.residual(state, action, reported) <= 1.0
    assert "model_error" in declared.description
    stale = np.array([50.0, 0.5])  # a frozen sensor at speed: still beyond what the env declares
    assert declared.residual(np.array([50.0, 9.0]), np.array([0.0]), np.array([50.0, 9.0])) > 1.0
    assert declared.residual(state, action, stale) > 1.0
    for bad in (lambda x, u: np.array([-1.0, 0.0]), lambda x, u: np.array([np.nan, 0.0]), lambda x, u: np.zeros(3)):
        with pytest.raises(ValueError, match="model_error must give 2 half-widths"):
            linear_monitor(base.model, bad).residual(state, action, reported)
