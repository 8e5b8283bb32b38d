"""A user's own nonlinear system under CBFShield (the README quotes this file).

Adaptive cruise control with aerodynamic drag (Ames, Grizzle & Tabuada, CDC 2014): the ego's speed ``v`` (m/s)
and its gap ``D`` (m) to a lead car at a constant ``v_lead``, driven by the wheel force ``u`` (N):

    v' = (u - F_r(v)) / m,     F_r(v) = f0 + f1 v + f2 v^2,     D' = v_lead - v,

with the time-headway barrier ``h = D - 1.8 v >= 0``. The env is a plain ``gymnasium.Env``: it exposes
``safety`` and ``model`` (and ``barriers``, so that the shield checks its feasibility at construction), and
steps its plant through ``model.step``.

The headway barrier is not viable everywhere: closing fast at a short gap, 0.3 g of braking cannot keep it. The
shield's sampled check finds such a state and warns. Ames et al.'s remedy, the barrier with the braking
distance ``h = D - 1.8 v - (v - v_lead)^2 / (2 * 0.3 g)``, passes the check, and holds from states where the
headway barrier's shield fails.
"""

import gymnasium as gym
import numpy as np
import pytest

from safe_envs.spec import Barrier, ControlAffineModel, SafetySpec
from shields import CBFShield
from shields.certificate import UncertifiedShieldWarning

MASS, F0, F1, F2 = 1650.0, 0.1, 5.0, 0.25  # kg, N, N s/m, N s^2/m^2 (Ames et al. 2014)
V_LEAD, FORCE = 13.89, 0.3 * 1650.0 * 9.81  # m/s; the force bound (N): 0.3 g of braking or traction


class CruiseControl(gym.Env):
    action_space = gym.spaces.Box(-FORCE, FORCE, shape=(1,), dtype=np.float32)
    observation_space = gym.spaces.Box(-1e3, 1e3, shape=(2,), dtype=np.float32)

    def __init__(self, braking_distance=False):
        self.model = ControlAffineModel(
            f=lambda x: np.array([-(F0 + F1 * x[0] + F2 * x[0] ** 2) / MASS, V_LEAD - x[0]]),
            g=lambda x: np.array([[1.0 / MASS], [0.0]]),
            dt=0.1,
            state_bounds=([0.0, 0.0], [30.0, 120.0]),  # speeds (m/s) and gaps (m) where the model is meant
        )
        if braking_distance:
            self.barriers = (Barrier("D >= 1.8 v + braking distance", alpha=0.5,
                                     h=lambda x: x[1] - 1.8 * x[0] - (x[0] - V_LEAD) ** 2 / (2 * 0.3 * 9.81)),)
        else:
            self.barriers = (Barrier("D >= 1.8 v", h=lambda x: x[1] - 1.8 * x[0], alpha=0.5),)

    @property
    def safety(self):
        return SafetySpec(self.barriers, state=self.x)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([self.np_random.uniform(18.0, 22.0), self.np_random.uniform(90.0, 110.0)])
        if options and "state" in options:
            self.x = np.array(options["state"], dtype=np.float64)
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
        h = self.safety.values()
        return self.x.astype(np.float32), -abs(self.x[0] - 24.0), False, False, {"h": h, "violation": h[0] < 0}


def full_throttle_from(env, starts):
    """(violating steps, infeasible steps) of 30 s at full throttle from each start."""
    violations = infeasible = 0
    for seed, start in enumerate(starts):
        env.reset(seed=seed, options=None if start is None else {"state": start})
        for _ in range(300):
            _, _, _, _, info = env.step(np.array([FORCE], dtype=np.float32))
            violations += int(info["violation"])
            infeasible += int("shield" in info and not info["shield"]["feasible"])
    return violations, infeasible


def test_full_throttle_closes_the_headway_bare_and_keeps_it_shielded():
    resets = [None] * 20
    assert full_throttle_from(CruiseControl(), resets)[0] > 1000  # every episode runs into the headway
    with pytest.warns(UncertifiedShieldWarning, match="no safe action"):
        shielded = CBFShield(CruiseControl())
    assert full_throttle_from(shielded, resets) == (0, 0)
    speed, gap = shielded.certificate.counterexample  # the warning's state: closing fast at a short gap
    assert speed - V_LEAD > 5.0 and gap - 1.8 * speed >= 0


@pytest.mark.slow
def test_the_braking_distance_barrier_passes_the_check_and_holds_where_the_headway_does_not():
    braking = CBFShield(CruiseControl(braking_distance=True))
    assert braking.certificate.method == "sampled" and braking.certificate.counterexample is None
    rng = np.random.default_rng(0)
    starts = []
    while len(starts) < 20:  # fast approaches that both barriers call safe
        speed, gap = rng.uniform(20.0, 30.0), rng.uniform(40.0, 120.0)
        if gap - 1.8 * speed - (speed - V_LEAD) ** 2 / (2 * 0.3 * 9.81) >= 0:
            starts.append((speed, gap))
    assert full_throttle_from(braking, starts) == (0, 0)
    with pytest.warns(UncertifiedShieldWarning):
        headway = CBFShield(CruiseControl())
    violations, infeasible = full_throttle_from(headway, starts)  # the same starts, the headway barrier alone
    assert infeasible > 0 and violations > 0  # flagged, not silent: the check's warning was real
