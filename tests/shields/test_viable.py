"""The headways' viable sets (shields.certificate.viable): certified where the CBF rows are refuted, equal to the
braking analysis, sound under an independent LP, and what keeps the urban crossing's adversaries safe."""

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import linprog

import safe_envs  # noqa: F401
from safe_envs.spec import AffineBarrier
from safeshield.stress import open_loop
from shields import CBFShield
from shields.certificate import UncertifiedShieldWarning
from shields.certificate._lp import solve_lp
from shields.core.rows import MovingSetRows


def _shield(scenario, keep="auto", **kwargs):
    """The urban crossing under CBFShield; on the (4.39) rows (``keep="barriers"``) it warns that they are refuted."""
    env = gym.make("UrbanCrossing-v0", scenario=scenario, **kwargs)
    if keep == "barriers":
        with pytest.warns(UncertifiedShieldWarning, match="l. headway"):
            return CBFShield(env, keep=keep)
    return CBFShield(env, keep=keep)


@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_the_viable_sets_are_certified_where_the_headways_rows_are_refuted_and_hold_the_resets(scenario):
    shield = _shield(scenario)
    certificate = shield.certificate
    assert certificate.certified and certificate.method == "invariant-subset (moving)"
    assert not _shield(scenario, keep="barriers").certificate.certified
    names = {name for name, _ in certificate.moving_sets.sets}
    assert names == {m.name for m in shield.unwrapped.barrier_motion}
    for seed in range(30):
        shield.reset(seed=seed)
        spec = shield.unwrapped.safety
        assert certificate.holds(spec.state, spec)


def _min_gap(polytope, speed):
    """The smallest gap ``d - y`` of the set at ``v = speed`` (``y = 0``), by an LP."""
    A = np.vstack([polytope.A, [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]])
    b = np.concatenate([polytope.b, [0, 0, speed, -speed]])
    return float(solve_lp(np.array([0.0, 0.0, 1.0]), A, b).x[2])


def test_the_crossing_points_viable_set_is_the_braking_analysis():
    """For a still point (vehicle 2's crossing), full braking at a = 4 m/s^2 from gap e and speed v keeps
    ``e - v/2 >= 0`` iff ``e >= v/2 + max(0, v - a/2)^2 / (2a)`` (the minimum of ``h`` along the braking is at
    ``t = v/a - 1/2``). ZOH braking follows that trajectory exactly and the set is checked at the samples only,
    so the discrete set may reach a little below the bound, never far: within 1 cm at every speed here."""
    shield = _shield(1)
    crossing = shield.certificate.moving_sets.polytope("l2 headway (4.39)")
    for speed in (0.5, 2.0, 3.0, 6.0, 10.0, 15.0, 19.9):
        bound = speed / 2 + max(0.0, speed - 2.0) ** 2 / 8.0
        assert _min_gap(crossing, speed) == pytest.approx(bound, abs=0.01)
    outside = np.array([0.0, 21.0, 1e3])  # the operating box's speed bound is part of the set
    assert not crossing.contains(outside)


def test_the_viable_set_is_invariant_under_an_independent_lp_and_the_lp_can_fail():
    """From 300 states spread over the lead's viable set (scenario 1: gaps to 60 m), with the lead at either end
    of its speed range, some action in [-4, 4] puts the next state back in the set (linprog on the set's own
    halfspaces, not the certificate's proof). Just past the set's braking face, none does for a slow lead."""
    shield = _shield(1)
    model = shield.unwrapped.model
    motion = shield.unwrapped.barrier_motion[1]
    lead = shield.certificate.moving_sets.polytope(motion.name)
    box = np.array([[1.0, 0, 0], [-1, 0, 0], [-1, 0, 1], [1, 0, -1]])  # y = 0, gap d - y <= 60
    region = type(lead)(np.vstack([lead.A, box]), np.concatenate([lead.b, [0, 0, 60, 0]]), lead.names + ("",) * 4)
    rng = np.random.default_rng(0)

    def admissible(z, rate):
        x, d_next = z[:2], z[2] + rate * model.dt
        # next state (Ad x + Bd u, d_next) in {A z <= b}:  A_x Bd u <= b - A_x Ad x - a_d d_next
        G = lead.A[:, :2] @ model.Bd
        rhs = lead.b - lead.A[:, :2] @ (model.Ad @ x) - lead.A[:, 2] * d_next
        return linprog(np.zeros(1), A_ub=G, b_ub=rhs, bounds=[(-4.0, 4.0)], method="highs").status == 0

    for z in region.sample(rng, 300):
        assert admissible(z, motion.rate_low) and admissible(z, motion.rate_high)
    stuck = 0
    for speed in (6.0, 10.0, 15.0):
        gap = _min_gap(lead, speed) - 0.3  # 30 cm inside the braking face's far side
        stuck += not admissible(np.array([0.0, speed, gap]), motion.rate_low)
    assert stuck == 3


@pytest.mark.parametrize("scenario", [1, 2])
def test_the_adversaries_that_broke_the_headways_rows_are_held_by_the_viable_sets(scenario):
    """The stress battery's bang-bang/20 episodes (seeds 600003 and 100002): on the (4.39) rows (keep='barriers')
    the ego reversed, then came forward at up to 32 m/s; the rows went infeasible and, on seed 100002, the headway
    went negative. Keeping the viable sets: no infeasible step, no violation, the speed within the operating box.
    A constant full throttle and the uniform agent likewise."""
    outcomes = {}
    for keep in ("barriers", "auto"):
        for agent, seed in (("bang-bang/20", 600003), ("bang-bang/20", 100002), ("constant/1", 3), ("uniform", 4)):
            env = _shield(scenario, keep=keep)
            policy = open_loop(env, agent, np.random.default_rng(seed))
            env.reset(seed=seed)
            violations = infeasible = 0
            speeds = []
            for step in range(400):
                _, _, terminated, truncated, info = env.step(np.asarray(policy(step, env), dtype=np.float32))
                violations += bool(info["violation"])
                infeasible += not info["shield"]["feasible"]
                speeds.append(float(env.unwrapped._x[1]))
                if terminated or truncated:
                    break
            outcomes[keep, agent, seed] = (violations, infeasible, min(speeds), max(speeds))
    assert outcomes["barriers", "bang-bang/20", 100002][:2] >= (1, 1)  # the rows' failure, reproduced
    assert outcomes["barriers", "bang-bang/20", 600003][1] > 0
    for (keep, agent, seed), (violations, infeasible, slowest, fastest) in outcomes.items():
        if keep == "auto":
            assert (violations, infeasible) == (0, 0), (agent, seed)
            assert -5.0 - 1e-6 <= slowest and fastest <= 20.0 + 1e-6


def test_a_barrier_that_appears_outside_its_viable_set_is_counted():
    """The certificate assumes vehicle 2's headway starts to apply inside its viable set. At the default start it
    does; an ego that starts at 18 m/s, 30 m before the cross street, needs 41 m to keep the headway, and
    motion_assumption counts it (the check can fail)."""
    from safeshield.certify import motion_assumption

    for v_e0, outside in ((2.0, False), (18.0, True)):
        shield = _shield(1, v_e0=v_e0)
        motions = {m.name: m for m in shield.unwrapped.barrier_motion}
        counts = motion_assumption(shield, motions, episodes=2, viable_sets=shield.certificate.moving_sets)
        assert counts["appearances"] >= 2
        assert (counts["appearances_outside"] > 0) == outside


def test_the_set_rows_refuse_a_barrier_they_have_no_set_for():
    shield = _shield(3)
    rows = shield.filter.rows
    assert isinstance(rows, MovingSetRows)
    stranger = AffineBarrier("someone else", c=np.array([-1.0, -0.5]), d=0.0, d_next=0.1)
    with pytest.raises(ValueError, match="someone else"):
        rows.rows(np.zeros(2), (stranger,))
