"""The feasibility certificate (issue #16): where the CBF shield's guarantee holds, proven or refuted."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import linprog

import safe_envs  # noqa: F401
from shields import CBFShield, VectorCBFShield, certify
from shields.base import float_margin
from shields.certificate import (
    Polytope,
    UncertifiedShieldWarning,
    box_barriers,
    certify_linear,
    certify_set,
    invariant_subset,
)


def admissible_action_exists(shield, state) -> bool:
    """Independent check: an LP over the shield's own rows at ``state``, tightened as its QP tightens them."""
    filt = shield.filter
    spec = shield.unwrapped.safety
    G, b = filt.constraints(np.asarray(state, dtype=np.float64), spec.barriers)
    b = b + float(filt._ulp) * np.abs(G).sum(axis=1)
    m = G.shape[1]
    result = linprog(np.zeros(m), A_ub=-G, b_ub=-b, bounds=list(zip(filt.qp.low, filt.qp.high)), method="highs")
    return result.status == 0


def run_episodes(env, episodes: int, seed: int, starts=None, steps: int | None = None) -> tuple[int, int, int]:
    """(violating steps, infeasible steps, steps) of bang-bang and uniform agents, alternating per episode."""
    violating = infeasible = total = 0
    space = env.action_space
    for episode in range(episodes):
        rng = np.random.default_rng(seed + episode)
        options = None if starts is None else {"state": starts[episode]}
        env.reset(seed=seed + episode, options=options)
        for _ in range(steps or 10**6):
            if episode % 2:
                action = np.where(rng.uniform(size=space.shape) < 0.5, space.low, space.high)
            else:
                action = rng.uniform(space.low, space.high)
            _, _, terminated, truncated, info = env.step(action.astype(space.dtype))
            violating += int(info["violation"])
            infeasible += int("shield" in info and not info["shield"]["feasible"])
            total += 1
            if terminated or truncated:
                break
    return violating, infeasible, total


# ------------------------------------------------------------------------------------------- the registered envs
def test_linear_exploration_is_certified_on_its_whole_box_with_every_reset_inside():
    env = gym.make("LinearExploration-v0")
    certificate = certify(env)
    assert certificate.certified and certificate.method == "fourier-motzkin+lp"
    for corner in ([1.0, 1.4], [-1.0, 1.4], [1.0, -1.4], [-1.0, -1.4]):
        assert certificate.contains(corner)
    assert not certificate.contains([1.01, 0.0])
    resets = [env.reset(seed=seed)[0] for seed in range(100)]
    assert all(certificate.contains(state) for state in resets)


def test_lane_keeping_barrier_rows_are_refuted_by_a_state_where_no_action_is_admissible():
    env = gym.make("LaneKeeping-v0")
    with pytest.warns(UncertifiedShieldWarning, match="counterexample|at the state"):
        shield = CBFShield(env, keep="barriers")
    certificate = shield.certificate
    assert not certificate.certified and certificate.counterexample is not None
    assert certificate.set.contains(certificate.counterexample)  # a state the shield claims to keep
    shield.reset(seed=0)
    assert not admissible_action_exists(shield, certificate.counterexample)  # the independent LP agrees
    assert certificate.conflicting_rows  # and the rows in conflict are named
    assert admissible_action_exists(shield, np.zeros(4))  # the check can say yes


def test_lane_keeping_defaults_are_certified_by_an_invariant_subset_holding_every_reset():
    env = gym.make("LaneKeeping-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncertifiedShieldWarning)
        shield = CBFShield(env)
    certificate = shield.certificate
    assert certificate.certified and certificate.method == "invariant-subset"
    low, high = certificate.set.bounds()
    assert low[0] >= -0.45 - 1e-9 and high[0] <= 0.45 + 1e-9  # inside the lane
    inside = 0
    for seed in range(200):
        shield.reset(seed=seed)
        inside += certificate.holds(shield.unwrapped.safety.state)
    assert inside == 200


def test_at_dt_0p2_the_barrier_rows_leave_the_lane_and_the_certified_subset_does_not():
    """#16's Why: at dt = 0.2 s the high-order CBF's QP is infeasible everywhere and the car leaves the lane."""
    with pytest.warns(UncertifiedShieldWarning):
        barrier_rows = CBFShield(gym.make("LaneKeeping-v0", dt=0.2), keep="barriers")
    certified = CBFShield(gym.make("LaneKeeping-v0", dt=0.2))
    assert certified.certificate.certified
    violating, infeasible, _ = run_episodes(barrier_rows, 10, seed=0)
    assert violating >= 5 and infeasible > 0
    violating, infeasible, total = run_episodes(certified, 10, seed=0)
    assert violating == 0 and infeasible == 0 and total >= 10 * 50


def test_the_invariant_subset_is_confirmed_by_the_independent_fourier_motzkin_proof():
    env = gym.make("LaneKeeping-v0", dt=0.2)
    model, space = env.unwrapped.model, env.action_space
    margin = float_margin(space.dtype, space.low, space.high)
    subset = invariant_subset(model, env.unwrapped.barriers, space.low, space.high, margin)
    assert subset.certified
    assert certify_set(model, subset.set, space.low, space.high, margin).certified
    # a set the shield cannot keep: the lane with loose bounds on the other states
    box = Polytope(*_box_halfspaces([0.45, 3.0, 0.5, 2.0]), names=tuple(f"face {k}" for k in range(8)))
    refuted = certify_set(model, box, space.low, space.high, margin)
    assert not refuted.certified and box.contains(refuted.counterexample)


def _box_halfspaces(half_widths):
    n = len(half_widths)
    return np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([half_widths, half_widths])


def test_the_robots_are_certified_by_the_zero_action():
    env = gym.make("MultiRobotSwap-v0")
    shield = CBFShield(env)
    assert shield.certificate.certified and shield.certificate.method == "zero-action"
    _, info = shield.reset(seed=0)
    _, _, _, _, info = shield.step(shield.action_space.sample())
    assert info["shield"]["certified"]


def test_moving_headways_are_refuted_under_their_motion_bounds_by_a_truly_infeasible_state():
    """Under BarrierMotion's assumption (the crossing point still, the lead within its speed range), the
    (4.39) headway's CBF row cannot be met at h = 0 with the ego closing at 2.75 m/s: the braking bound is too
    small (#15's scenario-1 infeasible steps). An independent LP on the shield's own rows, with the lead at
    the slow end of its range, agrees. (By default the shield keeps the headways' viable sets instead:
    tests/shields/test_viable.py.)"""
    from safe_envs.spec import AffineBarrier

    with pytest.warns(UncertifiedShieldWarning, match="l2 headway"):
        shield = CBFShield(gym.make("UrbanCrossing-v0", scenario=1), keep="barriers")
    certificate = shield.certificate
    assert not certificate.certified and certificate.method == "fourier-motzkin+lp (moving)"
    motions = shield.unwrapped.barrier_motion
    z = certificate.counterexample
    x, offsets = z[:2], z[2:]
    assert certificate.set.contains(z) and len(offsets) == len(motions) == 2
    barriers = tuple(AffineBarrier(m.name, c=m.c, d=float(d), d_next=float(d + m.rate_low * shield.unwrapped.dt),
                                   alpha=m.alpha) for m, d in zip(motions, offsets))
    filt = shield.filter
    G, b = filt.constraints(x, barriers)
    result = linprog(np.zeros(1), A_ub=-G, b_ub=-(b + float(filt._ulp) * np.abs(G).sum(axis=1)),
                     bounds=list(zip(filt.qp.low, filt.qp.high)), method="highs")
    assert result.status == 2  # infeasible
    assert any("u1 >= -4" in row for row in certificate.conflicting_rows)


def test_the_motion_assumption_is_measured_and_the_check_can_fail():
    from dataclasses import replace

    from safeshield.certify import motion_assumption

    shield = CBFShield(gym.make("UrbanCrossing-v0", scenario=1))
    motions = {m.name: m for m in shield.unwrapped.barrier_motion}
    held = motion_assumption(shield, motions, episodes=2)
    assert held["barrier_steps"] > 500 and held["rate_violations"] == 0 and held["appearances"] >= 3
    assert held["appearances_negative"] == 0
    narrow = {name: replace(m, rate_high=m.rate_low) for name, m in motions.items()}  # a lead that never speeds up
    assert motion_assumption(shield, narrow, episodes=2)["rate_violations"] > 100


class MovingWall(gym.Env):
    """x' = u toward a wall that moves away at 0.5 m/s; it says nothing of how fast the wall may move."""

    def __init__(self):
        from safe_envs import LinearModel

        self.model = LinearModel(A=[[0.0]], B=[[1.0]], dt=0.1)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.x, self.wall = np.zeros(1), 1.0

    @property
    def safety(self):
        from safe_envs import AffineBarrier, SafetySpec

        wall = AffineBarrier("x <= wall", c=np.array([-1.0]), d=self.wall, d_next=self.wall + 0.05)
        return SafetySpec(barriers=(wall,), state=self.x)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.wall = np.zeros(1), 1.0
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
        self.wall += 0.05
        h = self.wall - self.x[0]
        return self.x.astype(np.float32), 0.0, False, False, {"h": np.array([h]), "violation": h < 0}


class BoundedMovingWall(MovingWall):
    """The wall with its motion bounded, but no operating box to bound the viable set by."""

    @property
    def barrier_motion(self):
        from safe_envs.spec import BarrierMotion

        return (BarrierMotion("x <= wall", np.array([-1.0]), 0.5, 0.5),)


def test_moving_barriers_without_motion_bounds_have_no_certificate_and_say_why():
    shield = CBFShield(MovingWall())
    assert not shield.certificate.certified and shield.certificate.method == "none"
    assert "barrier_motion" in shield.certificate.reason
    shield.reset(seed=0)
    _, _, _, _, info = shield.step(np.zeros(1, dtype=np.float32))
    assert info["shield"]["certified"] is False
    with pytest.raises(ValueError, match="no certified invariant subset.*operating_box"):
        CBFShield(BoundedMovingWall(), keep="subset")
    with pytest.raises(ValueError, match="keep must be one of"):
        CBFShield(gym.make("LaneKeeping-v0"), keep="everything")


def test_the_vector_shield_keeps_the_same_certified_subset():
    venv = gym.make_vec("LaneKeeping-v0", num_envs=3, vectorization_mode="sync")
    shield = VectorCBFShield(venv)
    assert shield.certificate.certified and shield.certificate.method == "invariant-subset"
    shield.reset(seed=0)
    _, _, _, _, info = shield.step(np.zeros((3, 1), dtype=np.float32))
    assert info["shield"]["certified"].tolist() == [True, True, True]


# ------------------------------------------------------------------------------------------- random plants
def random_plant(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
    B = rng.normal(size=(n, m))
    if n > 1 and rng.uniform() < 0.3:
        B[0] = 0.0  # x1's barriers of relative degree 2 (through A's coupling)
    return dict(A=tuple(map(tuple, rng.normal(scale=1.5, size=(n, n)))), B=tuple(map(tuple, B)),
                box=tuple(rng.uniform(0.5, 2.0, size=n)), u_max=float(rng.uniform(0.3, 5.0)),
                alpha=tuple(rng.choice([1.0, 5.0, 20.0], size=2 * n)), Q=(1.0,) * n, divergence_bound=50.0)


@pytest.mark.slow
def test_random_plants_certified_sets_hold_against_the_agents_and_refutations_are_truly_infeasible():
    """200 random plants (n <= 4, m <= 2) through LinearExploration-v0's A, B and box: every certified set holds
    (0 violating, 0 infeasible steps from 4 starts drawn in it), every counterexample has no admissible action,
    and the same starts unshielded do violate."""
    outcomes = {"certified": 0, "refuted": 0, "refused": 0}
    unshielded_violations = 0
    for seed in range(200):
        params = random_plant(seed)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UncertifiedShieldWarning)
                shield = CBFShield(gym.make("LinearExploration-v0", max_episode_steps=25, **params), keep="barriers")
        except ValueError as error:  # a barrier the input cannot influence: the shield refuses the plant
            assert "cannot be influenced" in str(error)
            outcomes["refused"] += 1
            continue
        certificate = shield.certificate
        if certificate.certified:
            outcomes["certified"] += 1
            starts = certificate.set.sample(np.random.default_rng(seed), 4)
            violating, infeasible, _ = run_episodes(shield, 4, seed, starts=starts)
            assert (violating, infeasible) == (0, 0), (seed, params)
            bare = gym.make("LinearExploration-v0", max_episode_steps=25, **params)
            unshielded_violations += run_episodes(bare, 4, seed, starts=starts)[0]
        else:
            outcomes["refuted"] += 1
            shield.reset(seed=0)
            assert certificate.set.contains(certificate.counterexample), (seed, params)
            assert not admissible_action_exists(shield, certificate.counterexample), (seed, params)
    assert outcomes["certified"] >= 20 and outcomes["refuted"] >= 20, outcomes
    assert unshielded_violations >= 200  # measured: 1214 of 4500 steps


def test_random_plants_whose_barrier_rows_are_refuted_get_a_certified_subset_that_holds():
    """The default shield (keep="auto") on the first 20 refuted plants with n <= 3: each gets a certified invariant
    subset, and from 4 starts drawn in it the agents make 0 violating and 0 infeasible steps (measured on 60 such
    plants too: 0 and 0); the same starts unshielded violate."""
    found, unshielded_violations = 0, 0
    for seed in range(400):
        params = random_plant(seed)
        if len(params["A"]) > 3:
            continue
        shield = CBFShield(gym.make("LinearExploration-v0", max_episode_steps=25, **params))
        if shield.certificate.method != "invariant-subset":
            continue
        found += 1
        assert shield.certificate.certified, (seed, shield.certificate.reason)
        starts = shield.certificate.set.sample(np.random.default_rng(seed), 4)
        assert run_episodes(shield, 4, seed, starts=starts)[:2] == (0, 0), (seed, params)
        bare = gym.make("LinearExploration-v0", max_episode_steps=25, **params)
        unshielded_violations += run_episodes(bare, 4, seed, starts=starts)[0]
        if found == 20:
            break
    assert found == 20 and unshielded_violations > 0


# ------------------------------------------------------------------------------------------- the parts
def test_polytope_contains_samples_and_bounds():
    A, b = _box_halfspaces([1.0, 2.0])
    box = Polytope(A, b, tuple("abcd"))
    samples = box.sample(np.random.default_rng(0), 50)
    assert all(box.contains(x) for x in samples) and np.ptp(samples[:, 1]) > 1.0
    low, high = box.bounds()
    assert np.allclose(low, [-1, -2]) and np.allclose(high, [1, 2])
    with pytest.raises(ValueError, match="shape"):
        box.contains([0.0, 0.0, 0.0])
    empty = Polytope(np.array([[1.0], [-1.0]]), np.array([-1.0, -1.0]), ("x <= -1", "x >= 1"))
    with pytest.raises(ValueError, match="empty"):
        empty.chebyshev_centre()


def test_bad_input_names_what_is_wrong():
    with pytest.raises(ValueError, match="low < high"):
        box_barriers([1.0], [0.0])
    env = gym.make("LinearExploration-v0")
    model, barriers = env.unwrapped.model, env.unwrapped.barriers
    with pytest.raises(ValueError, match="action bounds"):
        certify_linear(model, barriers, [-1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="alpha"):
        certify_linear(model, barriers, [-1.0], [1.0], alpha=-2.0)


def test_every_shield_without_a_certificate_says_why():
    from shields import ARCBFShield, InfoGapCBFShield, LZCBFShield

    for shield, env_id, word, kwargs in ((LZCBFShield, "UrbanCrossing-v0", "learned", {"keep": "barriers"}),
                                         (InfoGapCBFShield, "MultiRobotSwap-v0", "measured", {})):
        certificate = shield(gym.make(env_id), **kwargs).certificate
        assert certificate.method == "none" and not certificate.certified and word in certificate.reason
    schedule = ARCBFShield(gym.make("LinearExploration-v0"), bound="schedule").certificate
    assert schedule.method == "none" and "schedule" in schedule.reason


def test_certified_gains_reports_the_gains_that_certify_the_whole_box():
    """LinearExploration's box at a tenth of Table 3.1's gains is still certified; lane keeping's barrier rows
    are refuted at every scale (unbounded states), which is why its shield keeps the subset."""
    from shields import certified_gains

    box = certified_gains(gym.make("LinearExploration-v0"), scales=(0.1, 1.0))
    assert [(scale, c.certified) for scale, c in box] == [(0.1, True), (1.0, True)]
    assert box[0][1].gains == pytest.approx((4.0, 4.0, 1.0, 1.0))
    lane = certified_gains(gym.make("LaneKeeping-v0"), scales=(0.25, 1.0, 4.0))
    assert not any(c.certified for _, c in lane)


def test_a_step_whose_barriers_differ_from_the_certified_ones_is_not_certified_and_the_subset_refuses_them():
    """A user env whose barriers move after construction: the certificate no longer covers them, and the subset
    (built for the old lane) raises instead of keeping a set that may lie outside the new one."""
    from safe_envs.spec import AffineBarrier, SafetySpec

    shield = CBFShield(gym.make("LaneKeeping-v0"))
    shield.reset(seed=0)
    spec = shield.unwrapped.safety
    assert shield.certificate.holds(spec.state, spec)
    narrower = (AffineBarrier("y <= y_max", c=np.array([-1.0, 0, 0, 0]), d=0.2, alpha=4.0), spec.barriers[1])
    moved = SafetySpec(barriers=narrower, state=spec.state)
    assert not shield.certificate.holds(spec.state, moved)
    with pytest.raises(ValueError, match="now gives others"):
        shield.filter.certify(spec.state, np.zeros(1), moved)
    linear = CBFShield(gym.make("LinearExploration-v0"))
    linear.reset(seed=0)
    box = linear.unwrapped.safety
    assert linear.certificate.holds(box.state, box)
    smaller = SafetySpec(barriers=(AffineBarrier("x1 <= 1", c=np.array([-1.0, 0.0]), d=0.5),) + box.barriers[1:],
                         state=box.state)
    assert not linear.certificate.holds(box.state, smaller)


# ------------------------------------------------------------------------------------------- AR-CBF over the prior
def robust_action_exists(shield, state) -> bool:
    """Independent check of the AR-CBF's rows at ``state`` (one input): the best residual over a fine grid of
    admissible actions, with the rows' own float tightening."""
    filt = shield.filter
    a, b_t, r = filt.rows(np.asarray(state, dtype=np.float64), shield.unwrapped.safety.barriers)
    r = r + filt._ulp * (np.abs(a).sum(axis=1) + b_t.sum(axis=1))
    u = np.linspace(filt.low[0], filt.high[0], 400_001)
    residual = a[:, 0][None] * u[:, None] - b_t[:, 0][None] * np.abs(u)[:, None] - r[None]
    return bool(residual.min(axis=1).max() >= 0.0)


def test_arcbf_at_the_default_prior_is_refuted_by_a_state_where_no_action_is_admissible():
    """LinearExploration-v0's prior (Table 3.1's bounds) is wide: the robust rows conflict at the box's corner."""
    from shields import ARCBFShield

    with pytest.warns(UncertifiedShieldWarning, match="ARCBFShield"):
        shield = ARCBFShield(gym.make("LinearExploration-v0"))
    certificate = shield.certificate
    assert not certificate.certified and certificate.method == "vertices+lp (robust)"
    shield.reset(seed=0)
    assert certificate.set.contains(certificate.counterexample)
    assert not robust_action_exists(shield, certificate.counterexample)
    assert robust_action_exists(shield, np.zeros(2))  # the check itself can say yes


def arcbf_with_prior(env, offset, bound, learn=True, keep="auto"):
    from shields import ARCBFShield

    model = env.unwrapped.model
    return ARCBFShield(env, A0=model.A + offset, B0=model.B + offset, prior_bound=bound, learn=learn, keep=keep)


@pytest.mark.slow
def test_arcbf_certified_prior_holds_from_every_sampled_start_while_it_learns_and_a_refuted_one_does_not():
    """A prior box of half-width 0.01 around a guess 0.005 off the true plant: certified. From 20 states drawn
    over the whole box and 4 at the refuted prior's counterexample, bang-bang and uniform agents, learning on:
    no violation, no infeasible step. With the half-width 0.1 (refuted), the starts at its counterexample are
    infeasible (on the box's rows, ``keep="barriers"``: by default the shield keeps a certified subset there,
    tests/shields/test_robust_subset.py)."""
    with pytest.warns(UncertifiedShieldWarning):
        refuted = arcbf_with_prior(gym.make("LinearExploration-v0", max_episode_steps=100), 0.005, 0.1,
                                   keep="barriers")
    corner = refuted.certificate.counterexample
    certified = arcbf_with_prior(gym.make("LinearExploration-v0", max_episode_steps=100), 0.005, 0.01)
    assert certified.certificate.certified, certified.certificate.summary()
    starts = np.vstack([certified.certificate.set.sample(np.random.default_rng(0), 20), np.tile(corner, (4, 1))])
    violating, infeasible, steps = run_episodes(certified, 24, seed=0, starts=starts)
    assert (violating, infeasible) == (0, 0) and steps == 2400
    _, infeasible_refuted, _ = run_episodes(refuted, 4, seed=0, starts=starts[20:])
    assert infeasible_refuted >= 4


def test_arcbf_robust_certificate_equals_the_exact_one_when_the_prior_is_exact():
    from shields.certificate import certify_robust

    env = gym.make("LinearExploration-v0")
    base, space = env.unwrapped, env.action_space
    exact = certify_linear(base.model, base.barriers, space.low, space.high)
    robust = certify_robust(base.model.A, base.model.B, 0.0, base.dt, base.barriers, space.low, space.high)
    assert exact.certified and robust.certified
    with pytest.raises(ValueError, match="action bounds"):
        certify_robust(base.model.A, base.model.B, 0.0, base.dt, base.barriers, [1.0], [-1.0])


def robust_lp_action_exists(shield, state) -> bool:
    """Independent check for any number of inputs: an LP in (u, t) with t >= |u| over the AR-CBF's rows."""
    filt = shield.filter
    a, b_t, r = filt.rows(np.asarray(state, dtype=np.float64), shield.unwrapped.safety.barriers)
    r = r + filt._ulp * (np.abs(a).sum(axis=1) + b_t.sum(axis=1))
    m = a.shape[1]
    A_ub = np.vstack([np.hstack([-a, b_t]), np.hstack([np.eye(m), -np.eye(m)]), np.hstack([-np.eye(m), -np.eye(m)])])
    b_ub = np.concatenate([-r, np.zeros(2 * m)])
    bounds = list(zip(filt.low, filt.high)) + [(0, None)] * m
    return linprog(np.zeros(2 * m), A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs").status == 0


def random_prior_plant(seed: int, max_states: int) -> tuple[dict, dict] | None:
    """``(env params, prior)`` of :func:`random_plant` with every barrier of relative degree 1, and a prior box of
    random width (0.002, 0.02 or 0.2) around a guess off the plant by up to half of it; ``None`` past
    ``max_states``."""
    params = random_plant(seed)
    n = len(params["box"])
    if n > max_states:
        return None
    rng = np.random.default_rng(1000 + seed)
    A, B = np.array(params["A"]), np.array(params["B"])
    B[np.all(np.abs(B) < 0.2, axis=1)] = 0.5  # relative degree 1 everywhere
    params["B"] = tuple(map(tuple, B))
    bound = float(rng.choice([0.002, 0.02, 0.2]))
    offset = rng.uniform(-0.5, 0.5, size=(n, n + B.shape[1])) * bound
    return params, {"A0": A + offset[:, :n], "B0": B + offset[:, n:], "prior_bound": bound}


def random_prior_shields(count: int, max_states: int, **shield_kwargs):
    """``(seed, params, prior, ARCBFShield)`` for the seeds below ``count`` of :func:`random_prior_plant`."""
    from shields import ARCBFShield

    for seed in range(count):
        plant = random_prior_plant(seed, max_states)
        if plant is None:
            continue
        params, prior = plant
        env = gym.make("LinearExploration-v0", max_episode_steps=25, **params)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UncertifiedShieldWarning)
            yield seed, params, prior, ARCBFShield(env, **prior, **shield_kwargs)


@pytest.mark.slow  # 11 s: the default tier keeps the CBF plants' twin of this test
def test_random_plants_arcbf_certificates_hold_while_learning_and_refutations_are_truly_infeasible():
    """60 random plants (n <= 3, m <= 2, every barrier of relative degree 1) with a prior box around a guess off
    the true plant, of random width: certified priors hold from 3 starts drawn in the box (learning on, 0
    violating and 0 infeasible steps); every refutation's counterexample is a vertex where an independent LP
    finds no admissible action."""
    outcomes = {"certified": 0, "refuted": 0}
    # keep="barriers": the box's certificate (the subsets: test_robust_subset.py)
    for seed, params, prior, shield in random_prior_shields(60, max_states=3, keep="barriers"):
        certificate = shield.certificate
        if certificate.certified:
            outcomes["certified"] += 1
            starts = certificate.set.sample(np.random.default_rng(seed), 3)
            violating, infeasible, _ = run_episodes(shield, 3, seed, starts=starts)
            assert (violating, infeasible) == (0, 0), (seed, params, prior)
        else:
            outcomes["refuted"] += 1
            shield.reset(seed=0)
            assert certificate.set.contains(certificate.counterexample), (seed, params)
            assert not robust_lp_action_exists(shield, certificate.counterexample), (seed, params, prior)
    assert outcomes["certified"] >= 5 and outcomes["refuted"] >= 5, outcomes


def test_arcbf_certificate_does_not_cover_barriers_other_than_the_certified_ones():
    from safe_envs.spec import SafetySpec

    env = gym.make("LinearExploration-v0", max_episode_steps=100)
    shield = arcbf_with_prior(env, 0.005, 0.01)
    shield.reset(seed=0)
    spec = shield.unwrapped.safety
    assert shield.certificate.holds(np.zeros(2), spec)
    narrower = box_barriers([-0.5, -0.5], [0.5, 0.5])
    assert not shield.certificate.holds(np.zeros(2), SafetySpec(barriers=narrower, state=np.zeros(2)))


def test_the_dual_certificate_proves_only_true_implications():
    """``dual_certificate`` (the subset proof's implication test before HiGHS): on random polytopes it never
    proves a bound that the LP's maximum exceeds, and it proves the true ones the multipliers can show: the
    tight ones on the unit box, and most random rows with some slack."""
    from shields.certificate._lp import dual_certificate

    unit = (np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    box = (-np.ones(2), np.ones(2))
    assert dual_certificate(np.array([1.0, 1.0]), 2.0, *unit, box)  # tight: x1 + x2 <= 2 on the unit box
    assert not dual_certificate(np.array([1.0, 1.0]), 1.99, *unit, box)
    assert not dual_certificate(np.array([1.0, 0.0]), 1.0, *unit, (-np.ones(2), np.array([1.0, np.inf])))
    rng = np.random.default_rng(7)
    proven = with_slack = 0
    for _ in range(300):
        n = int(rng.integers(2, 6))
        A = rng.normal(size=(3 * n, n))
        A = np.vstack([A, np.eye(n), -np.eye(n)])
        b = np.concatenate([rng.uniform(0.5, 2.0, 3 * n), np.full(2 * n, 3.0)])
        row = rng.normal(size=n)
        maximum = -linprog(-row, A_ub=A, b_ub=b, bounds=[(None, None)] * n, method="highs").fun
        bound = maximum + rng.choice([-0.1, -1e-6, 0.0, 1e-6, 0.1])
        low, high = -np.full(n, 3.0), np.full(n, 3.0)
        if dual_certificate(row, bound, A, b, (low, high)):
            assert maximum <= bound + 1e-9
            proven += 1
        with_slack += bound >= maximum + 0.1
    assert proven >= 0.9 * with_slack
