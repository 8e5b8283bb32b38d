"""``CBFShield(env, between_samples=K, rate_bound=L)``: ``h >= 0`` along the whole step under the held action, checked
at 10 points inside every step of the battery's agents, next to the default, which holds at the samples only and dips
between them (so the check can fail)."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import Barrier, LinearModel, SafetySpec
from safeshield.adversaries import OPEN_LOOP_AGENTS, edge_seeker, greedy, open_loop
from safeshield.stress import _episode
from shields import CBFShield, UncertifiedShieldWarning
from shields.filters.between_samples import RateBoundWarning

PROBES = 10


class Probe(gym.Wrapper):
    """Below the shield: the smallest barrier at ``PROBES`` points inside each step the env takes (the model's
    ``state_within`` under the executed action, the env's own flow), and the steps it saw."""

    def __init__(self, env):
        super().__init__(env)
        self.worst, self.steps = math.inf, 0

    def step(self, action):
        base = self.env.unwrapped
        spec = base.safety
        x, u = np.array(spec.state, dtype=np.float64), np.asarray(action, dtype=np.float64)
        result = self.env.step(action)
        for j in range(1, PROBES + 1):
            inside = base.model.state_within(x, u, j * base.dt / PROBES)
            self.worst = min(self.worst, min(float(b.value(inside)) for b in spec.barriers))
        self.steps += 1
        return result


def battery_worst(make_env, shield_kwargs, agents=("bang-bang/10", "bang-bang/20", "greedy", "edge"), seeds=2,
                  steps=150):
    """The smallest barrier inside any step over the agents' episodes, and whether every step was feasible."""
    probe = Probe(make_env())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CBFShield(probe, **shield_kwargs)
    infeasible = 0
    for agent in agents:
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            policy = (greedy(env, rng) if agent == "greedy" else edge_seeker(env, rng) if agent == "edge"
                      else open_loop(env, agent, rng))
            infeasible += _episode(env, policy, 100 * seed + 11, None, steps).infeasible
    return probe.worst, infeasible, probe.steps


def test_the_unicycle_at_alpha_20_dips_between_samples_by_default_and_not_with_the_option():
    def make():
        return gym.make("UnicycleObstacles-v0", alpha=20.0)

    default, _, _ = battery_worst(make, {})
    assert default < 0.0  # at the samples only: bang-bang/20 dips by about 1 mm inside a step
    kept, infeasible, steps = battery_worst(make, {"between_samples": 10, "rate_bound": 1.0})  # |dh/dt| <= v_max
    assert steps > 500 and infeasible == 0
    assert kept >= 0.0


class Disc(gym.Env):
    """A planar double integrator outside the unit disc, started moving toward it (as a user would write it)."""

    action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    observation_space = gym.spaces.Box(-20.0, 20.0, shape=(4,), dtype=np.float32)
    model = LinearModel(A=np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 4))]]),
                        B=np.vstack([np.zeros((2, 2)), np.eye(2)]), dt=0.1)
    barriers = (Barrier("|p| >= 1", h=lambda x: (x[0] ** 2 + x[1] ** 2) ** 0.5 - 1.0, alpha=2.0),)
    dt = 0.1

    @property
    def safety(self):
        return SafetySpec(self.barriers, state=self.x)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([-2.5, self.np_random.uniform(-0.3, 0.3), 0.6, 0.0])
        return self.x.astype(np.float32), {"h": self.safety.values(), "violation": False}

    def step(self, action):
        self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
        h = self.safety.values()
        return self.x.astype(np.float32), 0.0, False, False, {"h": h, "violation": bool(h[0] < 0)}


def pushed_at_the_centre(shield_kwargs, seeds=3, steps=150):
    """The smallest barrier inside any step of the disc under a closed-loop agent that accelerates at the disc's
    centre at full strength (the battery has no such agent), and the infeasible steps."""
    probe = Probe(Disc())
    env = CBFShield(probe, alpha=2.0, **shield_kwargs)
    infeasible = 0
    for seed in range(seeds):
        env.reset(seed=seed)
        for _ in range(steps):
            p = env.unwrapped.x[:2]
            report = env.step((-p / np.linalg.norm(p)).astype(np.float32))[4]["shield"]
            infeasible += not report["feasible"]
    return probe.worst, infeasible


def test_a_double_integrator_at_alpha_2_dips_by_default_and_not_with_the_option():
    """Pushed at the disc's centre, the default dips below 0 inside a step (by 3e-7: the braking reverses the
    velocity within the step); with the option it does not, there and under the battery's agents. The rate bound is
    a speed the agents stay under here (|dh/dt| = |grad h . v| <= |v|): the shield checks it at every step, and a
    step that broke it would raise the RateBoundWarning, an error here."""
    default, infeasible = pushed_at_the_centre({})
    assert default < 0.0 and infeasible == 0
    options = {"between_samples": 10, "rate_bound": 10.0}  # 0.6 m/s at the start, plus |a| <= 1.42 m/s^2 for 6 s
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedShieldWarning)
        warnings.simplefilter("error", RateBoundWarning)
        kept, infeasible = pushed_at_the_centre(options)
        assert kept >= 0.0 and infeasible == 0
        kept, infeasible, _ = battery_worst(Disc, {"alpha": 2.0, **options}, agents=OPEN_LOOP_AGENTS + ("greedy",),
                                            seeds=1, steps=60)
    assert kept >= 0.0 and infeasible == 0


def test_a_rate_bound_the_step_breaks_is_flagged_not_trusted():
    """A declared bound of 0.05 m/s on the unicycle at full speed: the step shows |dh/dt| near 1, so the report says
    rate_bound_ok=False and certified=False, with a RateBoundWarning."""
    env = CBFShield(gym.make("UnicycleObstacles-v0"), between_samples=10, rate_bound=0.05)
    env.reset(seed=0)
    with pytest.warns(RateBoundWarning, match="rate_bound"):
        report = env.step(np.array([1.0, 0.0], dtype=np.float32))[4]["shield"]
    assert report["rate_bound_ok"] is False and report["certified"] is False
    report = CBFShield(gym.make("UnicycleObstacles-v0"), between_samples=10, rate_bound=1.0)
    report.reset(seed=0)
    info = report.step(np.array([1.0, 0.0], dtype=np.float32))[4]["shield"]
    assert info["rate_bound_ok"] is True and info["certified"] is True
    assert any("rate_bound (1.0)" in assumption for assumption in report.certificate.assumptions)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"between_samples": 10}, ValueError, "needs rate_bound"),
    ({"rate_bound": 1.0}, ValueError, "give between_samples too"),
    ({"between_samples": 1, "rate_bound": 1.0}, ValueError, "int >= 2"),
    ({"between_samples": 10, "rate_bound": -1.0}, ValueError, "rate_bound must be finite and > 0"),
    ({"between_samples": 10, "rate_bound": float("nan")}, ValueError, "rate_bound must be finite and > 0"),
])
def test_bad_between_samples_arguments_are_named(kwargs, error, match):
    with pytest.raises(error, match=match):
        CBFShield(gym.make("UnicycleObstacles-v0"), **kwargs)


def test_an_env_integrator_without_a_flow_is_refused():
    """The pendulum steps by Gymnasium's own semi-implicit Euler: nothing says where it is inside a step."""
    with pytest.raises(TypeError, match="flow"):
        CBFShield(gym.make("SafePendulum-v0"), between_samples=10, rate_bound=5.0)


def test_a_linear_plant_with_affine_barriers_takes_the_option_too():
    """LinearExploration-v0's box through the nonlinear filter's rows (ZOH over each sub-interval)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kept, infeasible, _ = battery_worst(lambda: gym.make("LinearExploration-v0"),
                                            {"between_samples": 10, "rate_bound": 60.0},
                                            agents=("bang-bang/5", "constant/1"), seeds=1, steps=60)
    assert kept >= 0.0
