"""InfoGapCBFShield (§5.3): the share rule, the three allocations on §5.4's swap, the info-gap horizon, events."""

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import safe_envs  # noqa: F401
from agents.info_gap_swarm import InfoGapSwarmController
from safe_envs.spec import RelativeMeasurements, SafetySpec
from shields import InfoGapCBFShield
from shields.filters.infogap import InfoGapFilter, errors_beyond_horizon, share, steady_dip


def measured(relative, confidence) -> SafetySpec:
    """A safety spec that carries only the agents' measurements (what the info-gap filter reads)."""
    return SafetySpec(barriers=(), measurements=RelativeMeasurements(np.asarray(relative), np.asarray(confidence)))


def swap(allocation, safe_distance=0.3, errors=None, direction="harmful", symmetry_breaking="right-hand",
         turn=0.5, yield_distance=None, **kwargs):
    env_kwargs = dict(dt=0.01, safe_distance=safe_distance, error_direction=direction, max_episode_steps=4000)
    if errors is not None:
        env_kwargs["measurement_errors"] = errors
    env_kwargs.update(kwargs)
    controller = InfoGapSwarmController(gym.make("MultiRobotSwap-v0", **env_kwargs), allocation=allocation,
                                        symmetry_breaking=symmetry_breaking, turn=turn, yield_distance=yield_distance)
    return controller.rollout(seed=0)


@pytest.mark.parametrize("turn, yield_distance", [(0.3, 0.7), (0.3, 1.0), (0.5, 0.7)])
def test_section_5_4_equal_split_violates_info_gap_and_worst_case_do_not(turn, yield_distance):
    """§5.4's errors (0.01, 0.01, 0.2, 0.1, 0.01 m), harmful, D_s = 0.3, alpha_ij = 1, dt = 0.01, agents meeting
    at close range (right-hand rule within 0.7-1 m; with the default 1.5 m the agents keep apart and no
    allocation violates -- the README's scan)."""
    equal, info_gap, worst = (swap(a, turn=turn, yield_distance=yield_distance)
                              for a in ("equal", "info-gap", "worst-case"))
    assert equal.min_distance < 0.3  # Fig. 5.3 (measured 0.258, 0.291, 0.299 m)
    assert info_gap.min_distance >= 0.3  # Fig. 5.4
    assert worst.min_distance >= 0.3
    assert all(r.reached_all and r.infeasible_steps == 0 for r in (equal, info_gap, worst))
    # The thesis expects the worst-case baseline to be the slower one; measured here it is not: the info-gap
    # split gives agent 3 (confidence 5) a share of 0.05 against agent 1's, so it yields to everyone.
    assert worst.time_to_goals < info_gap.time_to_goals


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-3, 1e3), st.floats(1e-3, 1e3), st.floats(0.1, 10.0))
def test_share_rule(confidence_i, confidence_j, alpha):
    a_i, a_j = share(alpha, confidence_i, confidence_j)
    assert a_i + a_j == pytest.approx(alpha)  # (5.13)
    assert a_i / confidence_i == pytest.approx(a_j / confidence_j)  # (5.26): alpha_i phi_i = alpha_j phi_j
    if abs(confidence_i - confidence_j) > 1e-9 * max(confidence_i, confidence_j):
        assert (a_i > a_j) == (confidence_i > confidence_j)  # the more confident agent takes the larger share


def test_share_limits():
    assert share(2.0, 0.0, 5.0) == (0.0, 2.0)  # a failing sensor hands its share over (Remark 5.2)
    assert share(2.0, 5.0, 0.0) == (2.0, 0.0)
    assert share(2.0, 0.0, 0.0) == (1.0, 1.0)
    assert share(2.0, math.inf, 5.0) == (2.0, 0.0)
    assert share(2.0, 3.0, 7.0, "equal") == (1.0, 1.0)


def pair_step(distance, angle, phi, s, nominal, allocation="info-gap", dt=0.01, safe_distance=0.3):
    """Two agents, radial harmful errors of size phi_i * s: the applied actions, the shield's horizon, the truth."""
    filt = InfoGapFilter(2, 2, safe_distance, dt, -np.ones(4), np.ones(4), alpha=1.0, allocation=allocation)
    n = np.array([math.cos(angle), math.sin(angle)])
    p = np.array([n * distance / 2, -n * distance / 2])
    measurements = np.zeros((2, 2, 2))
    measurements[0, 1] = (p[0] - p[1]) + phi[0] * s * n  # measured farther than true: the harmful way
    measurements[1, 0] = (p[1] - p[0]) - phi[1] * s * n
    u, report = filt.certify(None, np.asarray(nominal, dtype=np.float32), measured(measurements, 1.0 / np.asarray(phi)))
    u = u.astype(np.float64).reshape(2, 2)
    gamma = -math.expm1(-dt)
    h = distance - safe_distance
    true_condition = float(n @ (u[0] - u[1]) * dt + gamma * h)
    p_next = p + u * dt
    h_next = float(np.linalg.norm(p_next[0] - p_next[1]) - safe_distance)
    return report, true_condition, h, h_next, gamma


@settings(max_examples=300, deadline=None)
@given(st.floats(0.3, 0.8), st.floats(0, 2 * math.pi), st.floats(0.01, 0.3), st.floats(0.01, 0.3),
       st.floats(0.0, 3.0), st.lists(st.floats(-1, 1), min_size=4, max_size=4),
       st.sampled_from(["info-gap", "equal"]))
def test_safe_within_the_info_gap_horizon(distance, angle, phi_i, phi_j, s, nominal, allocation):
    report, true_condition, h, h_next, gamma = pair_step(distance, angle, (phi_i, phi_j), s, nominal, allocation)
    if s <= report["horizon"]:
        assert true_condition >= -1e-9  # the pair's sampled ZCBF holds for the truth ...
        assert h_next >= (1 - gamma) * h - 1e-9  # ... so the true distance keeps its CBF decay
    else:
        assert true_condition < 1e-9  # past the horizon the certificate is gone


def test_outside_the_horizon_a_counterexample_exists():
    """Agents that both push in, 1 mm from D_s, with errors far past the horizon: the pair breaks D_s."""
    report, true_condition, h, h_next, _ = pair_step(0.301, 0.3, (0.2, 0.1), 1.0, [-1, -0.3, 1, 0.3])
    assert report["horizon"] < 1.0
    assert true_condition < 0 and h_next < 0
    # and the same step with exact measurements stays safe
    report, true_condition, _, h_next, _ = pair_step(0.301, 0.3, (0.2, 0.1), 0.0, [-1, -0.3, 1, 0.3])
    assert true_condition >= -1e-12 and h_next >= 0


def test_errors_beyond_the_horizon_are_judged_per_pair_with_the_truth():
    """``errors_beyond_horizon`` (what ``safeshield stress`` counts apart): pair (0, 1) measured with radial errors
    ``phi_i * 1`` needs ``s* >= 1``; covered at 1.5, not at 0.5; exact measurements are covered at any horizon, a
    negative (infeasible) one included; a pair with no errors stays covered beside one that is not."""
    from safe_envs.spec import DistanceBarrier

    phi = np.array([0.2, 0.1, 0.05])
    positions = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    true = positions[:, None, :] - positions[None, :, :]
    relative = true.copy()
    n01 = true[0, 1] / np.linalg.norm(true[0, 1])
    relative[0, 1] += phi[0] * n01  # agent 0 measures agent 1 too far, by phi_0 * 1
    relative[1, 0] -= phi[1] * n01
    barriers = tuple(DistanceBarrier(f"{i}{j}", (2 * i, 2 * i + 1), (2 * j, 2 * j + 1), 0.3)
                     for i, j in ((0, 1), (0, 2), (1, 2)))

    def judged(horizon_01, other=5.0, subtracted=None):
        horizons = np.full((3, 3), other)
        horizons[0, 1] = horizons[1, 0] = horizon_01
        spec = SafetySpec(barriers=barriers, state=positions.reshape(-1),
                          measurements=RelativeMeasurements(relative, 1.0 / phi))
        return errors_beyond_horizon(spec, horizons, subtracted).tolist()

    assert judged(0.5) == [True, False, False]
    assert judged(0.0, subtracted=phi) == [False, False, False]  # "worst-case" rows took the errors off already
    assert judged(0.4, subtracted=phi / 2) == [True, False, False]  # half taken off: needs 0.5
    assert judged(1.5) == [False, False, False]
    assert judged(1.0 - 1e-6) == [True, False, False]
    assert judged(1.0) == [False, False, False]  # a tie (the error drawn at its bound, within rounding) is covered
    relative[:] = true  # exact measurements
    assert judged(-1.0, other=-1.0) == [False, False, False]


def test_the_shield_reports_each_pairs_horizon():
    report, *_ = pair_step(0.5, 0.3, (0.2, 0.1), 0.0, [-1, -0.3, 1, 0.3])
    horizons = report["pair_horizons"]
    assert horizons.shape == (2, 2) and horizons[0, 1] == horizons[1, 0] == report["horizon"]
    assert np.isinf(np.diag(horizons)).all()


def test_steady_dip_bound_orders_the_allocations():
    errors = (0.01, 0.01, 0.2, 0.1, 0.01)
    # info-gap: twice the harmonic mean of the worst pair's errors; equal: their arithmetic mean
    assert steady_dip(1.0, 0.01, errors, "info-gap") == pytest.approx(2 * 0.2 * 0.1 / 0.3)
    assert steady_dip(1.0, 0.01, errors, "equal") == pytest.approx(0.15)
    assert steady_dip(1.0, 0.01, errors, "worst-case") == 0.0


@pytest.mark.slow
def test_symmetric_swap_deadlocks_without_the_rule_and_not_with_it():
    plain = swap("equal", errors=(0.0,) * 5, symmetry_breaking=None, max_episode_steps=2500)
    assert not plain.reached_all  # all five stall near the centre (25 s simulated)
    for errors in ((0.0,) * 5, None):  # error-free, and §5.4's errors
        for allocation in ("equal", "info-gap", "worst-case"):
            rollout = swap(allocation, errors=errors)
            assert rollout.reached_all and rollout.time_to_goals < 20.0, (allocation, errors)


def test_renegotiates_only_on_events():
    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0", dt=0.05), sensing_radius=4.0)  # neighbours on the circle
    obs, _ = env.reset(seed=0)
    counts = []
    for k in range(80):
        if k == 40:
            env.unwrapped.confidence[2] = 0.0  # agent 3's sensor fails: only its pairs renegotiate
        _, _, _, _, info = env.step(np.zeros(10, dtype=np.float32))
        counts.append(info["shield"]["renegotiations"])
    first = counts[0]
    assert first == 5  # the first step: each of the 5 sensed pairs (adjacent agents) negotiates once
    assert counts[39] == first  # nothing moves, nothing changes: no communication
    # the step after the change (its info carries the new confidence) renegotiates agent 3's two pairs only
    assert counts[41] - counts[39] == sum(1 for pair in env.filter.shares if 2 in pair) == 2
    assert counts[-1] == counts[41]
    failed_pairs = {pair: shares for pair, shares in env.filter.shares.items() if 2 in pair}
    assert failed_pairs
    for (i, _j), (_, _, alpha_i, alpha_j) in failed_pairs.items():  # the neighbour takes the whole alpha_ij = 1
        assert (alpha_i, alpha_j) == ((0.0, 1.0) if i == 2 else (1.0, 0.0))


def test_sensing_radius_drops_far_pairs_and_twenty_agents_swap_safely():
    env = gym.make("MultiRobotSwap-v0", n_agents=20, radius=6.0, dt=0.02, measurement_errors=(0.0,) * 20,
                   max_episode_steps=1500)
    controller = InfoGapSwarmController(env, sensing_radius=1.5)
    rollout = controller.rollout(seed=0)
    pairs = [controller.env.step(np.zeros(40, dtype=np.float32))[4]["shield"]["neighbour_pairs"]]
    assert rollout.min_distance >= 0.3 and rollout.infeasible_steps == 0
    assert rollout.reached_all and rollout.time_to_goals < 25.0, rollout.reach_time  # measured 17.3 s
    assert pairs[0] < 190  # of the 20 * 19 / 2 pairs, only the sensed ones


def test_only_measurements_enter_the_rows():
    """The filter takes measurements and confidences, nothing else: the same inputs, the same action."""
    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0"))
    _, info = env.reset(seed=0)
    action = np.full(10, 0.5, dtype=np.float32)
    first, _ = env.filter.certify(None, action, measured(info["relative_measurements"], info["confidence"]))
    env.unwrapped._p = env.unwrapped._p + 5.0  # the true positions move; the measurements given do not
    second, _ = env.filter.certify(None, action, measured(info["relative_measurements"], info["confidence"]))
    assert np.array_equal(first, second)


def test_infeasible_measured_overlap_gives_the_least_violating_action():
    filt = InfoGapFilter(3, 2, 0.3, 0.01, -np.ones(6), np.ones(6))
    measurements = np.zeros((3, 3, 2))
    offsets = {(0, 1): [0.1, 0.0], (0, 2): [-0.1, 0.0], (1, 2): [-0.2, 0.0]}
    for (i, j), delta in offsets.items():  # agent 0 measured 0.1 m from both others, on opposite sides
        measurements[i, j], measurements[j, i] = delta, -np.asarray(delta)
    u, report = filt.certify(None, np.zeros(6, dtype=np.float32), measured(measurements, np.ones(3)))
    assert not report["feasible"]
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)


@pytest.mark.parametrize("action, match", [
    (np.full(10, np.nan, dtype=np.float32), "InfoGapCBFShield: action must be finite"),
    (np.zeros(3), r"InfoGapCBFShield: action must have shape \(10,\)"),
])
def test_bad_actions_raise(action, match):
    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="allocation must be one of"):
        InfoGapCBFShield(gym.make("MultiRobotSwap-v0"), allocation="greedy")
    with pytest.raises(ValueError, match="sensing_radius must exceed"):
        InfoGapCBFShield(gym.make("MultiRobotSwap-v0"), sensing_radius=0.3)
    with pytest.raises(TypeError, match="no distance barriers"):
        InfoGapCBFShield(gym.make("LinearExploration-v0"))
    with pytest.raises(RuntimeError, match="reset"):
        InfoGapCBFShield(gym.make("MultiRobotSwap-v0")).step(np.zeros(10, dtype=np.float32))
    with pytest.raises(ValueError, match="need measurements"):
        InfoGapFilter(2, 2, 0.3, 0.01, -np.ones(4), np.ones(4)).certify(None, np.zeros(4),
                                                                        measured(np.zeros((3, 3, 2)), np.ones(2)))


@pytest.mark.parametrize("allocation", ["info-gap", "worst-case"])
def test_all_agents_at_once_equal_the_agent_by_agent_qps(allocation):
    """The batched solve (every agent's QP (5.28) by active-set enumeration) gives the agent-by-agent DAQP / closed
    form answers, feasibility and row slacks, over a crowded 12-robot swap with harmful errors; the crowd makes
    some agents' rows conflict (the slack QP), and those agents are compared too."""
    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0", n_agents=12, radius=2.0, error_direction="harmful"),
                           allocation=allocation)
    obs, _ = env.reset(seed=1)
    from agents import LQR

    controller = LQR.from_env(env)  # straight to the goals: the robots meet at the centre
    shield = env.filter
    rng = np.random.default_rng(0)
    compared = conflicts = 0
    for _ in range(60):
        spec = env.unwrapped.safety
        measurements = np.asarray(spec.measurements.relative)
        pairs = shield.neighbours(measurements)
        shield._negotiate(pairs, np.asarray(spec.measurements.confidence, dtype=float))
        space = env.action_space
        nominal = np.clip(controller.predict(obs)[0] + rng.normal(0, 0.3, space.shape), space.low, space.high)
        u_nom = nominal.astype(np.float32).astype(np.float64).reshape(shield.n, shield.dim)
        batched = shield._solve_batched(u_nom, measurements, pairs)
        each = shield._solve_each(u_nom, measurements, pairs, range(shield.n))
        np.testing.assert_allclose(batched[0], each[0], rtol=0, atol=1e-6)
        assert batched[1] == each[1]
        np.testing.assert_array_equal(np.isnan(batched[3]), np.isnan(each[3]))  # the same rows have slacks
        assert (~np.isnan(each[3])).any()
        np.testing.assert_allclose(batched[3], each[3], rtol=0, atol=1e-6)  # NaN (no row) equal to NaN
        compared += 1
        conflicts += not each[1]
        obs, *_ = env.step(nominal.astype(np.float32))
    assert compared == 60


def test_an_agent_squeezed_between_two_neighbours_falls_back_to_its_slack_qp():
    """Agent 0 inside D_s of two neighbours on opposite sides: its rows conflict, the batched solve leaves it to
    the agent-by-agent slack QP (feasible False), and both paths agree."""
    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0", n_agents=3, radius=2.0))
    env.reset(seed=0)
    shield = env.filter
    positions = np.array([[0.0, 0.0], [0.2, 0.0], [-0.2, 0.0]])  # D_s is 0.3 m
    measurements = positions[:, None, :] - positions[None, :, :]  # exact measurements
    pairs = shield.neighbours(measurements)
    shield._negotiate(pairs, np.ones(3))
    u_nom = np.zeros((3, 2))
    batched = shield._solve_batched(u_nom, measurements, pairs)
    each = shield._solve_each(u_nom, measurements, pairs, range(3))
    assert not each[1] and not batched[1]
    np.testing.assert_allclose(batched[0], each[0], rtol=0, atol=1e-6)


def test_robots_all_pushed_to_the_centre_dip_only_where_the_horizon_misses_the_declared_errors():
    """A closed-loop adversary the battery does not have: every robot heads for the centre at full speed. With §5.4's
    harmful errors the info-gap split lets the pairs settle up to 1 cm inside ``D_s``; at every one of those steps
    the shield had flagged that its horizon did not cover the env's declared error bounds (``bounds_covered``) and
    so reported the step ``certified=False``, the one flag that excuses a violation in the battery. ``"worst-case"``
    subtracts the bounds and covers them at every step: no violation. With exact measurements no violation
    either."""
    from safeshield import stress as battery

    def to_centre(step, env):
        p = env.unwrapped._p
        return (-p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)).reshape(-1)

    def run(allocation, **env_kwargs):
        env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0", **env_kwargs), allocation=allocation)
        flags, violations = [], 0
        env.reset(seed=0)
        for step in range(400):
            _, _, _, _, info = env.step(to_centre(step, env).astype(np.float32))
            flags.append(info["shield"]["bounds_covered"])
            violations += info["violation"]
            if info["violation"]:
                assert not info["shield"]["bounds_covered"] and not info["shield"]["certified"]
        return battery._episode(env, to_centre, 0, None, 400), flags, violations

    outcome, flags, violations = run("info-gap")
    assert violations > 100 and outcome.violations == 0 and outcome.uncertified > 100 and -0.02 < outcome.min_h < 0
    assert not all(flags)
    outcome, flags, violations = run("worst-case")
    assert violations == 0 and outcome.violations == 0 and all(flags)
    outcome, flags, violations = run("info-gap", measurement_errors=(0.0,) * 5)
    assert violations == 0 and outcome.violations == 0 and all(flags)


def test_the_measurement_norms_are_numpys_bit_for_bit():
    """The filter's norms (its squares added in order, for speed) equal ``np.linalg.norm`` bit for bit, in every
    dimension they are used for, on vectors of wildly different magnitudes, zeros and NaN included."""
    from shields.filters.infogap import _norms

    rng = np.random.default_rng(5)
    for dim in range(1, 10):
        vectors = rng.normal(size=(40, 30, dim)) * 10.0 ** rng.uniform(-8, 8, size=(40, 30, dim))
        vectors[0, 0] = 0.0
        vectors[1, 1, 0] = np.nan
        np.testing.assert_array_equal(_norms(vectors), np.linalg.norm(vectors, axis=-1))
