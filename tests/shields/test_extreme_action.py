"""The extreme-action certificate (:mod:`shields.certificate.extreme_action`): its per-state test on synthetic agents,
and on ``HighwayIntersection-v0``, where at every certified step the action it names passes the shield unchanged."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import ExternalAgent, LinearModel, SafetySpec
from shields import LZCBFShield
from shields.certificate.extreme_action import ExtremeActionTest
from shields.core.tolerances import EXTREME_ACTION_MARGIN

MODEL = LinearModel(A=np.array([[0.0, 1.0], [0.0, 0.0]]), B=np.array([[0.0], [1.0]]), dt=0.2)


def agent(name, value, b, approach_bound=0.0):
    """A barrier ``l = c.x + b z + d`` at ``x = 0``: a yield (``b = 1``, raised by braking) or a lead (``b = -1``)."""
    c = np.array([-1.0, -0.5]) if b > 0 else np.array([1.0, 0.5])
    return ExternalAgent(name, z=0.0, lateral=0.0, ahead=True, c=c, b=b, d=value, approach_bound=approach_bound)


def test_one_bound_must_raise_every_barrier():
    test = ExtremeActionTest(MODEL, [-5.0], [5.0])
    x = np.zeros(2)

    def judged(*agents):
        spec = SafetySpec(barriers=(), state=x, agents=agents)
        return test.action(spec), test.holds(x, spec)

    yields, leads = judged(agent("a", 1.0, 1), agent("b", 2.0, 1)), judged(agent("a", 1.0, -1), agent("b", 0.1, -1))
    assert yields[0].tolist() == [-5.0] and yields[1]
    assert leads[0].tolist() == [5.0] and leads[1]
    assert judged(agent("a", 1.0, 1), agent("b", 1.0, -1)) == (None, False)  # pulled both ways
    assert judged(agent("a", 1.0, 1, approach_bound=None))[1] is False  # nothing bounds the agent
    assert judged(agent("a", EXTREME_ACTION_MARGIN / 2, 1))[1] is False
    assert judged(agent("a", -0.1, 1))[1] is False
    assert judged() == (pytest.approx(np.array([-5.0])), True)  # nobody sensed: every action meets the (no) rows


@pytest.mark.slow
def test_on_the_highway_the_certified_action_passes_unchanged_at_every_certified_step():
    """Counted over 6 episodes of three agents: every certified step was feasible, and at each the shield's own
    ``certify`` (side-effect free) passes the certificate's action unchanged. Some steps are not certified (the
    ego yields at one zone and goes first at another)."""
    env = LZCBFShield(gym.make("HighwayIntersection-v0"))
    test = env.certificate.per_state
    assert env.certificate.certified and env.certificate.method == "extreme-action"
    certified = uncertified = 0
    for seed, policy in [(0, "random"), (1, "random"), (2, "full"), (3, "full"), (4, "bang-bang"), (5, "bang-bang")]:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        pending = False  # the model monitor's mismatch of the step before (docs/guarantees.md, the highway)
        for step in range(65):
            spec = env.safety_spec
            holds = env.certificate.holds(spec.state, spec)
            if holds:
                _, report = env.certify(spec.state, test.action(spec).astype(np.float32), spec)
                assert report["feasible"] and report["solver"] == "none", (seed, step, report)
            action = {"random": rng.uniform(-5, 5, 1), "full": np.array([5.0]),
                      "bang-bang": np.array([5.0 if step % 4 < 2 else -5.0])}[policy]
            _, _, terminated, truncated, info = env.step(action.astype(np.float32))
            mismatch = info["shield"]["model_mismatch"]
            assert info["shield"]["certified"] == (holds and not pending and not mismatch)
            pending = mismatch
            assert info["shield"]["feasible"] or not holds
            certified, uncertified = certified + holds, uncertified + (not holds)
            if terminated or truncated:
                break
    assert certified > 100 and uncertified > 0, (certified, uncertified)


def test_viable_sets_are_refused_where_the_env_states_approach_bounds():
    with pytest.raises(ValueError, match="extreme-action"):
        LZCBFShield(gym.make("HighwayIntersection-v0"), keep="viable")
    assert LZCBFShield(gym.make("HighwayIntersection-v0"), keep="barriers").certificate.method == "extreme-action"


def test_a_per_state_certificate_is_not_judged_from_barriers_alone():
    """The vector shields' shared-barrier path (``holds_shared``) sees no agents: asked of the extreme-action
    certificate it would have called every state certified (no barriers, all >= 0); it refuses."""
    env = LZCBFShield(gym.make("HighwayIntersection-v0"))
    env.reset(seed=0)
    spec = env.safety_spec
    with pytest.raises(TypeError, match="holds_batch"):
        env.certificate.holds_shared(np.array([spec.state]), ())
    assert env.certificate.holds_batch(np.array([spec.state]), [spec]).tolist() == [env.certificate.holds(spec.state,
                                                                                                           spec)]
