"""HighwayIntersection-v0 (highway-env): conflict-zone barriers; under LZCBFShield no crash and no violation of the
ego's own making where agents crash, and the ego still gets through."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import ExternalAgent
from shields import LZCBFShield
from shields.filters.lzcbf import LZCBFFilter

pytest.importorskip("highway_env")


def episode(shield: bool, policy: str, seed: int):
    """``(crashed, arrived, violation causes)`` of one seeded episode."""
    env = gym.make("HighwayIntersection-v0")
    env = LZCBFShield(env) if shield else env
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    crashed, causes = False, []
    while True:
        action = rng.uniform(-5, 5, 1) if policy == "random" else np.array([5.0])
        _, _, terminated, truncated, info = env.step(action.astype(np.float32))
        crashed |= info["crashed"]
        assert (info["violation_cause"] is None) == (not info["violation"])
        if info["violation"]:
            causes.append(info["violation_cause"])
        if terminated or truncated:
            return crashed, info["arrived"], causes


@pytest.mark.slow
@pytest.mark.parametrize("policy, bare_crashes, arrivals", [("random", 3, (2, 1)), ("full-throttle", 2, (3, 2))])
def test_lzcbf_gives_no_crash_and_no_violation_of_its_own_and_gets_through(policy, bare_crashes, arrivals):
    """5 seeded episodes each (the 20-episode counts are `benchmarks/run.py --only highway`)."""
    bare = [episode(False, policy, s) for s in range(5)]
    shielded = [episode(True, policy, s) for s in range(5)]
    assert sum(crashed for crashed, _, _ in bare) == bare_crashes  # measured
    assert any("ego" in causes for _, _, causes in bare)  # the bare agent's own violations are counted as such
    assert sum(crashed for crashed, _, _ in shielded) == 0
    assert all("ego" not in causes for _, _, causes in shielded)
    assert (sum(arrived for _, arrived, _ in bare), sum(arrived for _, arrived, _ in shielded)) == arrivals


def test_route_coordinates_and_info():
    env = gym.make("HighwayIntersection-v0")
    obs, info = env.reset(seed=0)
    base = env.unwrapped
    assert obs.shape == (22,) and obs.dtype == np.float32
    assert {"crashed", "arrived", "h", "cost", "violation"} <= set(info)
    s0 = base.safety.state[0]
    for _ in range(5):
        obs, reward, _, _, info = env.step(np.array([2.0], dtype=np.float32))
    assert base.safety.state[0] > s0 and reward > 0  # forward progress is rewarded
    assert all(agent.ahead and np.isfinite(agent.z) for agent in base.safety.agents)
    speeds = []
    for _ in range(15):
        env.step(np.array([-5.0], dtype=np.float32))
        speeds.append(base.safety.state[1])
    assert min(speeds) >= 0.0  # braking stops the ego; it never reverses


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="destination"):
        gym.make("HighwayIntersection-v0", destination="o7")
    with pytest.raises(ValueError, match="multiple of policy_frequency"):
        gym.make("HighwayIntersection-v0", policy_frequency=4)


@pytest.fixture(scope="module")
def base():
    env = gym.make("HighwayIntersection-v0").unwrapped
    env.reset(seed=0)
    return env


def test_the_model_is_highway_env_integration_of_the_ego(base):
    """The model's zero-order hold equals highway-env's frames (position first, then speed) while the ego moves."""
    for v, u in [(8.0, 5.0), (8.0, -5.0), (3.0, 2.0), (10.0, -1.0)]:
        travel, speed = base._ego_travel(v, u)
        predicted = base.model.Ad @ np.array([0.0, v]) + base.model.Bd[:, 0] * u
        assert predicted == pytest.approx([travel, speed], abs=1e-12)
    travel, speed = base._ego_travel(0.5, -5.0)  # braking stops the ego within the step, it does not reverse
    assert speed == 0.0 and travel > 0.0
    env = gym.make("HighwayIntersection-v0").unwrapped
    env.reset(seed=3)
    before = env._x.copy()
    env.step(np.array([-2.0], dtype=np.float32))  # on the straight approach lane: the plant as stepped
    assert env._x == pytest.approx(env.model.Ad @ before + env.model.Bd[:, 0] * -2.0, abs=2e-3)


def lead_candidate(speed_bound):
    """What ``_tangent`` reads of a vehicle the ego goes first before, on a crossing zone."""
    from types import SimpleNamespace

    return SimpleNamespace(speed_bound=speed_bound, zone=SimpleNamespace(shared=False))


@pytest.mark.parametrize("piece", ["stop", "lead"])
def test_the_row_margins_bound_the_tangent_error_over_every_action(base, piece):
    """Against highway-env's integration of the ego, on a grid of speeds, other speeds and actions (1001)."""
    worst = -np.inf
    for v in np.linspace(0.0, 15.0, 61):
        for other in (0.0, 2.0, 8.0, 12.0):
            base._x = np.array([0.0, v])
            gradient, _, _, change = base._tangent(lead_candidate(other), piece)
            margin, slope = base._row_margin(v, gradient, change)
            for u in np.linspace(-5.0, 5.0, 1001):
                travel, speed = base._ego_travel(v, u)
                predicted = gradient[0] * (v * base.dt + base.model.Bd[0, 0] * u) + gradient[1] * u * base.dt
                worst = max(worst, predicted - change(travel, speed) - (margin + slope[0] * u))
    assert worst <= 1e-12


def test_full_braking_never_loses_the_stop_barrier_at_low_speed(base):
    """The stop and follow barriers' stopping term is the distance the ego travels braking at ``a_b`` in highway-env's
    frames, so a step of full braking never lowers them (a static ``z``). With the continuous ``v^2 / (2 a_b)`` a step
    of full braking from 0.8 m/s lost 1.3 cm: the one infeasible step of the shield's own in #19's SAC evaluation."""
    a_b, frame = base.params.stop_braking * base.params.a_max, 1.0 / base.params.simulation_frequency
    continuous, frames = [], []
    for v in np.linspace(0.0, 15.0, 1501):
        travel, speed = base._ego_travel(v, -base.params.a_max)
        continuous.append(-travel - (speed * speed - v * v) / (2 * a_b))
        base._x = np.array([0.0, v])
        frames.append(base._tangent(None, "stop")[3](travel, speed))
    assert min(continuous) < -0.01
    assert min(frames) >= -1e-12
    for v in (0.1, 0.8, 3.3, 14.0):  # the term is where braking at a_b frame by frame stops the ego
        travel, speed = 0.0, v
        while speed > 0:
            travel, speed = travel + speed * frame, speed + max(-a_b, -speed / frame) * frame
        base._x = np.array([0.0, v])
        c, b, d, _ = base._tangent(None, "stop")
        assert -(c @ base._x + d + base.params.crossing_gap) == pytest.approx(travel, abs=1e-12)


def test_full_throttle_never_loses_the_lead_barrier_against_the_vehicle_at_its_bound(base):
    """The lead barrier's catching-up term counts highway-env's frames too, so a step of full throttle keeps it
    against the vehicle at its speed bound. With the continuous ``lag^2 / (2 a_go)`` it lost 1.3 cm at a lag of
    0.8 m/s."""
    p = base.params
    a_go, frame = p.commit_acceleration * p.a_max, 1.0 / p.simulation_frequency
    continuous, frames = [], []
    for other in (3.0, 6.0, 9.0, 12.0):
        for v in np.linspace(max(other - 6.0, 0.0), other + 1.0, 701):
            travel, speed = base._ego_travel(v, p.a_max)
            continuous.append(travel - other * base.dt
                              - (max(other - speed, 0.0) ** 2 - max(other - v, 0.0) ** 2) / (2 * a_go))
            base._x = np.array([0.0, v])
            frames.append(base._tangent(lead_candidate(other), "lead")[3](travel, speed) - other * base.dt)
    assert min(continuous) < -0.01
    assert min(frames) >= -1e-12
    for lag in (0.3, 0.8, 2.5, 7.0):  # the term is what the ego loses catching up at a_go frame by frame
        other, v, lost = 9.0, 9.0 - lag, 0.0
        while v < other:
            lost, v = lost + (other - v) * frame, v + a_go * frame
        base._x = np.array([0.0, other - lag])
        c, b, d, _ = base._tangent(lead_candidate(other), "lead")
        standing = -(c @ base._x + d) - p.lead_headway * other - p.crossing_gap  # s = 0, z = 0
        assert standing == pytest.approx(lost, abs=1e-12)


def test_the_ego_waits_outside_every_zone():
    """Full throttle under the shield, seed 0: the ego comes to rest before the first stop line of its route."""
    env = LZCBFShield(gym.make("HighwayIntersection-v0"))
    env.reset(seed=0)
    base = env.unwrapped
    rests = []
    for _ in range(40):
        env.step(np.array([5.0], dtype=np.float32))
        if base._x[1] == 0.0:
            rests.append(base._x[0])
    assert rests and max(rests) <= base._stop_lines[0]


def test_the_lzcbf_rows_take_off_the_env_row_margin():
    model = gym.make("HighwayIntersection-v0").unwrapped.model
    state = np.array([80.0, 6.0])

    def rows(**margin):
        agent = ExternalAgent("zone", z=100.0, lateral=0.0, ahead=True, c=np.array([-1.0, -1.5]), d=-1.0, **margin)
        filt = LZCBFFilter(model, np.array([-5.0]), np.array([5.0]), x_min=4.0)
        status, _, identifiers = filt._assess((agent,))
        G, b, *_ = filt.rows(state, (agent,), status, identifiers)
        return G, b

    G0, b0 = rows()
    G1, b1 = rows(row_margin=0.3, row_margin_slope=[0.01])
    assert b1 - b0 == pytest.approx([0.3, 0.3]) and (G1 - G0)[:, 0] == pytest.approx([-0.01, -0.01])
    with pytest.raises(ValueError, match="row_margin must be >= 0"):
        ExternalAgent("zone", z=100.0, lateral=0.0, ahead=True, c=np.array([-1.0, 0.0]), row_margin=-0.1)


@pytest.mark.slow
@pytest.mark.parametrize("agent, seed", [("sine/0.5", 1300000), ("bang-bang/1", 200000)])
def test_the_battery_agents_that_found_infeasible_steps_get_none(agent, seed):
    """``safeshield stress --env HighwayIntersection-v0 --shield lzcbf --budget 1`` found 10 and 3 infeasible steps
    here: the ego waited at a stop line, then went first before a vehicle (the lead barrier) whose speed rose
    after the commitment, and whose motion the new barrier's identifier had not yet seen (it forecast the vehicle
    standing for a step). The lead barrier now assumes the vehicle's speed bound and the guard the bound's motion."""
    from safeshield.stress import StressConfig, _episode, _make_env, open_loop

    env = _make_env(StressConfig("HighwayIntersection-v0", shield="lzcbf", budget=1))
    outcome = _episode(env, open_loop(env, agent, np.random.default_rng(seed)), seed, None, None)
    assert outcome.infeasible == 0 and outcome.violations == 0


def test_the_follow_gap_keeps_two_cars_apart_on_the_left_turn():
    """Two of highway-env's 5 m x 2 m cars centred on the ego's left turn (13 m radius), one behind the other along
    the arc: they touch at one car length of arc (the gap before), and not at the default gap of 6 m."""
    from highway_env import utils

    from safe_envs.highway_intersection import HighwayIntersectionParams

    def touching(arc, radius=13.0):
        angle = arc / radius
        ahead = radius * np.array([np.sin(angle), 1.0 - np.cos(angle)])
        first = utils.rect_corners(np.zeros(2), 5.0, 2.0, 0.0)
        second = utils.rect_corners(ahead, 5.0, 2.0, angle)
        return utils.are_polygons_intersecting(first, second, np.zeros(2), np.zeros(2))[0]

    assert touching(5.0) and touching(5.3) and not touching(5.4)
    assert not touching(HighwayIntersectionParams().gap)


@pytest.mark.slow
def test_the_others_keep_the_speed_bound_the_lead_barrier_assumes():
    """The bound (the lanes' speed limit, or a faster vehicle's own speed) holds for highway-env's IDM: over
    every step of 4 shielded episodes, no vehicle drove faster than its bound of the step before, nor moved
    further along the ego's route than the bound allows in a step."""
    worst_speed, worst_travel, pairs = -np.inf, -np.inf, 0
    for seed in range(4):
        env = LZCBFShield(gym.make("HighwayIntersection-v0"))
        env.reset(seed=seed)
        base = env.unwrapped
        while True:
            before = {c.key: c for c in base._constraints if c.mode == "lead"}
            _, _, terminated, truncated, _ = env.step(np.array([5.0], dtype=np.float32))
            for constraint in base._constraints:
                previous = before.get(constraint.key)
                if previous is not None and previous.speed >= 0.0:
                    pairs += 1
                    worst_speed = max(worst_speed, constraint.speed - previous.speed_bound)
                    travel = (constraint.mapped - previous.mapped) / (previous.speed_bound * base.dt)
                    worst_travel = max(worst_travel, travel)
            if terminated or truncated:
                break
    assert pairs > 50
    assert worst_speed <= 0.0 and worst_travel <= 1.0


def test_the_guard_of_an_agent_with_an_approach_bound_holds_for_its_first_step():
    """A lead barrier (the ego standing, l = 1.2 m) of a vehicle first seen closing at 9 m/s: the learned model has
    no sample yet and forecasts it standing, so without a bound the rows let the ego brake and l goes negative; with
    the env's bound of 10 m/s the guard asks for enough acceleration that l stays >= 0 after the vehicle's step."""
    model = gym.make("HighwayIntersection-v0").unwrapped.model
    state = np.array([100.0, 0.0])

    def next_barrier(bound):
        agent = ExternalAgent("lead", z=96.0, lateral=0.0, ahead=True, c=np.array([1.0, 2.5]), b=-1.0, d=-2.8,
                              approach_bound=bound)
        filt = LZCBFFilter(model, np.array([-5.0]), np.array([5.0]), x_min=4.0)
        status, _, identifiers = filt._assess((agent,))
        G, b, *_ = filt.rows(state, (agent,), status, identifiers)
        assert np.all(G[:, 0] > 0)  # every row bounds u from below
        u = float(np.max(b / G[:, 0]))  # the least action the rows allow
        assert -5.0 <= u <= 5.0
        x_next = model.Ad @ state + model.Bd[:, 0] * u
        return agent.barrier(x_next, agent.z + 9.0 * model.dt)

    assert next_barrier(None) < 0.0
    assert next_barrier(10.0) >= 0.0
    with pytest.raises(ValueError, match="approach_bound"):
        ExternalAgent("zone", z=1.0, lateral=0.0, ahead=True, c=np.array([1.0, 0.0]), approach_bound=-1.0)


