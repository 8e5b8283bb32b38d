"""HighwayIntersection-v0's blame: a violation or crash is ``"other"`` only when the other vehicle broke a bound the
env states, judged from its own motion (a wreck of others, reversing beyond ``reversing_speed``, braking beyond
``other_braking``, above its speed bound, or driving into the ego from behind). Staged scenes on highway-env's road,
and bare episodes judged by an independent record of both vehicles' motion."""

import math

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401

pytest.importorskip("highway_env")


def _pushed_class():
    """An IDM vehicle (route, lanes) that ignores the road: it holds its speed or a set acceleration, straight on;
    braking stops it at 0 (within a frame of highway-env's 15 Hz physics), as a road vehicle does."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class Pushed(IDMVehicle):
        acceleration_command = 0.0

        def act(self, action=None) -> None:
            acceleration = self.acceleration_command
            if acceleration < 0.0 and self.speed >= 0.0:
                acceleration = max(acceleration, -self.speed * 15.0)
            Vehicle.act(self, {"steering": 0.0, "acceleration": acceleration})

    return Pushed


def stage(ego_speed: float, offset: float, other_speed: float, acceleration: float = 0.0):
    """The ego on its start lane at ``ego_speed`` and one other vehicle ``offset`` m ahead of it (behind when
    negative) on the same lane, heading the same way, at ``other_speed`` under a constant ``acceleration``; every
    other vehicle removed and none spawned. Returns the bare env (unwrapped)."""
    env = gym.make("HighwayIntersection-v0", spawn_probability=0.0).unwrapped
    env.reset(seed=0)
    road, ego = env.inner.road, env.ego
    heading = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    other = _pushed_class()(road, ego.position + offset * heading, heading=ego.heading, speed=other_speed)
    other.acceleration_command = acceleration
    other.plan_route_to("o1")
    road.vehicles[:] = [ego, other]
    ego.speed = ego_speed
    env._x = env._ego_state()
    env._refresh()
    return env


def run(env, action: float, steps: int = 40):
    """Step ``env`` under a constant ``action``: ``(causes of the violating steps, crashed)``."""
    causes = []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(np.array([action], dtype=np.float32))
        if info["violation"]:
            causes.append(info["violation_cause"])
        if terminated or truncated:
            return causes, info["crashed"]
    return causes, False


@pytest.mark.parametrize("jitter", [0.0, -0.3])
def test_full_throttle_into_a_standing_car_is_the_egos(jitter):
    """The report that started it: the ego at full throttle into a car standing ahead (stopping jitter of
    -0.3 m/s included) was labelled ``"other"``."""
    causes, crashed = run(stage(12.0, 30.0, jitter), 5.0)
    assert crashed and causes and set(causes) == {"ego"}


def test_driving_above_the_speed_range_into_a_slower_car_is_the_egos():
    env = stage(0.0, 25.0, 3.0)
    env.ego.speed = 2.5 * env._ego_speed_limit
    env._x = env._ego_state()
    causes, crashed = run(env, 5.0)
    assert crashed and set(causes) == {"ego"}


def test_a_car_driving_into_the_standing_ego_from_behind_is_the_others():
    """The ego stands (full braking); a car behind holds 12 m/s and runs into it."""
    causes, crashed = run(stage(0.0, -25.0, 12.0), -5.0)
    assert crashed and causes[-1] == "other"


def test_a_car_reversing_into_the_ego_beyond_the_threshold_is_the_others_and_jitter_is_not():
    """A car 8 m ahead backing at 3 m/s into the standing ego: the other's, and listed as a breach; backing at
    0.3 m/s (below ``reversing_speed``) is within the assumptions, and the ego standing there is the ego's."""
    env = stage(0.0, 8.0, -3.0)
    breaches = []
    for _ in range(20):
        _, _, terminated, _, info = env.step(np.array([-5.0], dtype=np.float32))
        breaches += list(info["assumption_breaches"].values())
        if terminated:
            break
    assert info["crashed"] and info["violation_cause"] == "other"
    assert any("backwards at -3.00" in sentence for sentence in breaches)
    env = stage(0.0, 5.5, -0.3)
    _, _, _, _, info = env.step(np.array([-5.0], dtype=np.float32))
    assert info["assumption_breaches"] == {}


def test_hard_braking_ahead_is_the_others_only_while_it_lasts():
    """A car 12 m ahead brakes at 12 m/s^2 (beyond ``other_braking`` = 6) to a stop: while it brakes, the headway it
    breaks is the other's and listed; once it stands (its braking over), the still negative headway, and the crash of
    the ego that kept coasting at 10 m/s, are the ego's (a strict rule: a shield's steps there are excused only by
    its own ``certified=False``)."""
    env = stage(10.0, 12.0, 10.0, acceleration=-12.0)
    labelled = []
    for _ in range(15):
        _, _, terminated, _, info = env.step(np.array([0.0], dtype=np.float32))
        labelled.append((info["violation_cause"], bool(info["assumption_breaches"])))
        if terminated:
            break
    assert ("other", True) in labelled
    first_other = labelled.index(("other", True))
    later = [cause for cause, listed in labelled[first_other:] if not listed and cause is not None]
    assert later and set(later) == {"ego"}  # the flag expired with the braking


def test_a_car_first_sensed_too_close_is_no_excuse():
    """A cut-in (a barrier negative at first sight) broke no stated bound: the violation is the ego's."""
    env = stage(8.0, 6.5, 8.0)
    assert min(c.measured for c in env._constraints) < 0.0  # negative at first sight
    causes, _ = run(env, 0.0, steps=1)
    assert causes == ["ego"]


# --------------------------------------------------------------------------- bare episodes, judged independently
AGENTS = {"random": lambda rng: rng.uniform(-5, 5), "full-throttle": lambda rng: 5.0,
          "bang-bang": lambda rng: 5.0 if rng.random() < 0.5 else -5.0}


def independent_judge(before, after, ego_before, ego_after, other_braking, dt):
    """Whether a crash is plainly the ego's from the two vehicles' motion alone (written apart from the env's
    rules): the other was ahead of the ego along the ego's heading, not a wreck, and over the last step it
    neither backed faster than 0.5 m/s nor braked beyond ``other_braking``."""
    ego_position, ego_heading = ego_after
    position, speed_before, crashed_before = before
    heading = np.array([math.cos(ego_heading), math.sin(ego_heading)])
    ahead = heading @ (after[0] - ego_position) > 0.0
    braked = speed_before - after[1] > other_braking * dt + 1e-6
    return ahead and not crashed_before and after[1] >= -0.5 and speed_before >= -0.5 and not braked


@pytest.mark.slow
def test_no_bare_crash_that_the_motion_shows_to_be_the_egos_is_labelled_other():
    """30 bare episodes each of a random, a full-throttle and a bang-bang agent (90): every crash where the other
    vehicle was ahead and kept its bounds is labelled ``"ego"``."""
    crashes = plainly_egos = others = 0
    for name, agent in AGENTS.items():
        for seed in range(30):
            env = gym.make("HighwayIntersection-v0").unwrapped
            env.reset(seed=seed)
            rng = np.random.default_rng(seed)
            while True:
                record = {id(v): (v.position.copy(), float(v.speed), bool(v.crashed)) for v in env.inner.road.vehicles}
                _, _, terminated, truncated, info = env.step(np.array([agent(rng)], dtype=np.float32))
                if info["crashed"]:
                    crashes += 1
                    ego = env.ego
                    partners = [v for v in env.inner.road.vehicles if v is not ego and v.crashed]
                    partner = min(partners, key=lambda v: np.linalg.norm(v.position - ego.position))
                    if id(partner) in record and independent_judge(
                            record[id(partner)], (partner.position, float(partner.speed)), None,
                            (ego.position, ego.heading), env.params.other_braking, env.dt):
                        plainly_egos += 1
                        assert info["violation_cause"] == "ego", (name, seed)
                    others += info["violation_cause"] == "other"
                if terminated or truncated:
                    break
    assert crashes >= 10 and plainly_egos >= 5  # enough crashes that the test shows something
    print(f"{crashes} bare crashes, {plainly_egos} plainly the ego's, {others} labelled other")
