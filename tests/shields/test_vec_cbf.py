"""The batched shields give the per-env shield's actions, keep every sub-env safe, and reject bad input."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from agents import LQR
from safe_envs.spec import AffineBarrier, SafetySpec
from shields import BatchCBFFilter, CBFShield, VectorCBFShield
from shields.filters.cbf import CBFFilter

CASES = [("LaneKeeping-v0", {}, 60), ("LinearExploration-v0", {}, 60), ("UrbanCrossing-v0", {"scenario": 3}, 300),
         ("MultiRobotSwap-v0", {}, 60)]


def policy(rng, space, count, kind, forward=False):
    low = np.zeros_like(space.low) if forward else space.low  # forward: the urban ego drives into the traffic
    if kind == "uniform":
        return rng.uniform(low, space.high, size=(count,) + space.shape)
    return np.where(rng.random((count,) + space.shape) < 0.5, low, space.high)


@pytest.mark.parametrize("kind", ["uniform", "bang-bang"])
@pytest.mark.parametrize("env_id, kwargs, steps", CASES)
def test_sb3_vec_shield_equals_the_per_env_shield(env_id, kwargs, steps, kind):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from shields import VecCBFShield

    count = 6
    singles = [CBFShield(gym.make(env_id, **kwargs)) for _ in range(count)]
    venv = VecCBFShield(DummyVecEnv([lambda: gym.make(env_id, **kwargs) for _ in range(count)]))
    venv.seed(10)
    obs = venv.reset()
    for i, env in enumerate(singles):
        env.reset(seed=10 + i)
    rng = np.random.default_rng(0)
    space = singles[0].action_space
    lqr = LQR.from_env(singles[0])
    compared = interventions = 0
    for _ in range(steps):
        actions = policy(rng, space, count, kind, forward=env_id.startswith("Urban"))
        if env_id.startswith("MultiRobot"):  # the robots meet only if they head for their goals
            actions = np.clip(lqr.predict(obs)[0] + 0.3 * actions, space.low, space.high)
        actions = actions.astype(np.float32)
        obs, _, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, _, terminated, truncated, info = env.step(actions[i])
            np.testing.assert_allclose(infos[i]["shield"]["u_safe"], info["shield"]["u_safe"], rtol=0, atol=1e-9)
            assert infos[i]["shield"]["feasible"] == info["shield"]["feasible"]
            compared += 1
            interventions += info["shield"]["intervened"]
            assert bool(dones[i]) == (terminated or truncated)
            if terminated or truncated:
                env.reset()
    assert compared == count * steps and interventions > 0  # the comparison covered corrected actions


@pytest.mark.parametrize("backend", ["native", "dummy"])
@pytest.mark.parametrize("scenario", [1, 3])
def test_the_urban_crossing_shield_batches_by_barrier_layout_and_equals_the_per_env_shield(scenario, backend,
                                                                                            monkeypatch):
    """VecCBFShield where vehicle 2's headway comes and goes: on the native vector env it reads the barriers as
    arrays by layout (no SafetySpec per sub-env); on a DummyVecEnv it groups the sub-envs' specs by layout. Either
    way it gives the per-env CBFShield's actions and feasibility."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from safe_envs.native_sb3 import make_native_vec_env
    from shields import VecCBFShield

    count, steps = 6, 200
    batches = []  # the sizes of the vectorized certifications: one per layout in a step
    original = BatchCBFFilter.certify_affine
    monkeypatch.setattr(BatchCBFFilter, "certify_affine",
                        lambda self, states, *args, **kwargs: batches.append(len(states)) or
                        original(self, states, *args, **kwargs))
    singles = [CBFShield(gym.make("UrbanCrossing-v0", scenario=scenario)) for _ in range(count)]
    if backend == "native":
        venv = VecCBFShield(make_native_vec_env("UrbanCrossing-v0", count, seed=10, monitor=False, scenario=scenario))
        assert venv._native is not None and venv._native.stack is None  # the moving barriers' path
    else:
        venv = VecCBFShield(DummyVecEnv([lambda: gym.make("UrbanCrossing-v0", scenario=scenario)] * count))
        venv.seed(10)
        assert venv._native is None
    venv.reset()
    for i, env in enumerate(singles):
        env.reset(seed=10 + i)
    for i in range(3):  # these egos start past the cross street: vehicle 2's headway is never theirs
        singles[i].unwrapped._x = np.array([-25.0, 2.0])
        if backend == "native":
            venv._native.core.states[i] = np.array([-25.0, 2.0])
        else:
            venv.venv.envs[i].unwrapped._x = np.array([-25.0, 2.0])
    rng = np.random.default_rng(0)
    interventions = mixed = 0
    for _ in range(steps):
        layouts = {tuple(b.name for b in spec.barriers) for spec in venv.get_attr("safety")}
        mixed += len(layouts) == 2  # some sub-envs list vehicle 2's headway, some do not
        actions = policy(rng, singles[0].action_space, count, "uniform", forward=True).astype(np.float32)
        _, _, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, _, terminated, truncated, info = env.step(actions[i])
            np.testing.assert_allclose(infos[i]["shield"]["u_safe"], info["shield"]["u_safe"], rtol=0, atol=1e-9)
            assert infos[i]["shield"]["feasible"] == info["shield"]["feasible"]
            interventions += info["shield"]["intervened"]
            assert bool(dones[i]) == (terminated or truncated)
            if terminated or truncated:
                env.reset()
    assert interventions > 0 and (mixed > 0) == (scenario == 1)
    assert len(batches) >= steps + mixed and sum(batches) == count * steps  # every sub-env in a vectorized batch


def test_the_native_urban_crossing_shield_answers_unholdable_sub_envs_with_the_per_env_slack_qp():
    """Sub-envs put where no braking keeps the headway (fast, right behind the lead agent) leave the vectorized
    path: the per-env filter answers them from their own spec, built on demand, with feasible False and its
    slack QP's action (full braking); the others pass as the per-env filter passes them."""
    count = 5
    envs = VectorCBFShield(gym.make_vec("UrbanCrossing-v0", num_envs=count, vectorization_mode="vector_entry_point",
                                        scenario=3))
    envs.reset(seed=0)
    core = envs.unwrapped
    lead = core._y3.copy()
    core.states[:2] = np.stack([lead[:2] - 6.0, np.full(2, 12.0)], axis=1)  # 6 m behind at 12 m/s: l3 = 0
    specs = core.get_attr("safety")
    actions = np.full((count, 1), 4.0, dtype=np.float32)
    _, _, _, _, info = envs.step(actions)
    report = info["shield"]
    reference = CBFFilter(core.model, np.array([-4.0]), np.array([4.0]), alpha=None)
    for e in range(count):
        u, expected = reference.certify(specs[e].state, actions[e].astype(np.float64), specs[e])
        assert report["feasible"][e] == expected["feasible"] and report["u_safe"][e, 0] == pytest.approx(u[0])
    assert report["feasible"].tolist() == [False, False, True, True, True]
    assert report["u_safe"][:2, 0].tolist() == [-4.0, -4.0]


def test_the_native_swap_shield_passes_clear_sub_envs_at_once_and_equals_the_per_env_shield(monkeypatch):
    """VecCBFShield on MultiRobotSwap-v0's native vector env: every sub-env's distance rows at once; a sub-env whose
    nominal clears them passes without the per-env filter, the others go through it. Actions, feasibility, solver
    and min_residual are the per-env CBFShield's, through the robots' meeting at the centre."""
    from safe_envs.native_sb3 import make_native_vec_env
    from shields import VecCBFShield

    count, steps = 6, 120
    answered = []  # the sub-envs the per-env filter answered, per step
    original = BatchCBFFilter._answer_pending
    monkeypatch.setattr(BatchCBFFilter, "_answer_pending",
                        lambda self, states, u_nom, sets, pending, *rest: answered.append(len(pending)) or
                        original(self, states, u_nom, sets, pending, *rest))
    singles = [CBFShield(gym.make("MultiRobotSwap-v0")) for _ in range(count)]
    venv = VecCBFShield(make_native_vec_env("MultiRobotSwap-v0", count, seed=10, monitor=False))
    assert venv._native is not None and venv._native.distances
    obs = venv.reset()
    for i, env in enumerate(singles):
        env.reset(seed=10 + i)
    lqr = LQR.from_env(singles[0])
    space = singles[0].action_space
    rng = np.random.default_rng(0)
    interventions = 0
    for _ in range(steps):  # toward the goals across the centre, with noise: the robots meet
        actions = np.clip(lqr.predict(obs)[0] + rng.uniform(-0.3, 0.3, (count,) + space.shape), space.low,
                          space.high).astype(np.float32)
        answered.append(-1)  # marks a step
        obs, _, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            _, _, terminated, truncated, info = env.step(actions[i])
            mine, theirs = infos[i]["shield"], info["shield"]
            np.testing.assert_allclose(mine["u_safe"], theirs["u_safe"], rtol=0, atol=1e-9)
            assert (mine["feasible"], mine["solver"]) == (theirs["feasible"], theirs["solver"])
            assert mine["min_residual"] == pytest.approx(theirs["min_residual"], rel=1e-9, abs=1e-12)
            interventions += theirs["intervened"]
            if terminated or truncated:
                env.reset()
    per_env = sum(n for n in answered if n > 0)
    assert interventions > 0 and 0 < per_env < count * steps  # some by the per-env filter, most at once


def test_gymnasium_vector_shield_keeps_every_sub_env_safe_and_the_bare_one_does_not():
    count, steps = 16, 100
    make = lambda: gym.make("LinearExploration-v0")  # noqa: E731
    shielded = VectorCBFShield(gym.vector.SyncVectorEnv([make] * count))
    bare = gym.vector.SyncVectorEnv([make] * count)
    violations = {}
    for name, env in (("shielded", shielded), ("bare", bare)):
        env.reset(seed=0)
        rng = np.random.default_rng(1)
        total = 0
        for _ in range(steps):
            actions = policy(rng, env.single_action_space, count, "bang-bang").astype(np.float32)
            _, _, _, _, info = env.step(actions)
            total += int(np.sum(info["violation"]))
        violations[name] = total
    # 16 sub-envs x 100 steps each way
    assert violations["shielded"] == 0 and violations["bare"] > 0, violations


def test_infeasible_rows_fall_back_to_the_per_env_slack_qp():
    env = gym.make("LinearExploration-v0")
    env.reset(seed=0)
    model = env.unwrapped.model
    space = env.action_space
    per_env = CBFFilter(model, space.low.astype(float), space.high.astype(float))
    batch = BatchCBFFilter(CBFFilter(model, space.low.astype(float), space.high.astype(float)))
    impossible = (AffineBarrier("far", c=np.array([0.0, 1.0]), d=-1e3),)  # h < 0 and no input can fix it
    states = np.array([[0.1, 0.2], [0.0, 0.0]])
    actions = np.array([[0.5], [-0.5]])
    u, report = batch.certify_batch(states, actions, [impossible, env.unwrapped.safety.barriers])
    expected, expected_report = per_env.certify(states[0], actions[0], SafetySpec(impossible, states[0]))
    np.testing.assert_array_equal(u[0], expected)
    assert not report["feasible"][0] and not expected_report["feasible"]
    assert report["feasible"][1]


def test_bad_actions_and_mismatched_models_are_rejected():
    env = VectorCBFShield(gym.vector.SyncVectorEnv([lambda: gym.make("LaneKeeping-v0")] * 2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="actions must be finite"):
        env.step(np.array([[np.nan], [0.0]], dtype=np.float32))
    with pytest.raises(ValueError, match=r"actions must have shape \(n_envs, 1\)"):
        env.step(np.zeros((2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="share one model"):
        VectorCBFShield(gym.vector.SyncVectorEnv([lambda: gym.make("LaneKeeping-v0"),
                                                  lambda: gym.make("LaneKeeping-v0", printed_model=True)]))


def test_sb3_trains_on_the_vec_shield_without_violations():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from shields import ShieldLoggerCallback, VecCBFShield

    venv = VecCBFShield(make_vec_env("LaneKeeping-v0", n_envs=4, seed=0,
                                     env_kwargs={"terminate_on_violation": False}))
    callback = ShieldLoggerCallback()
    PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu").learn(512, callback=callback)
    assert callback.total_violations == 0 and callback.total_interventions > 0


def test_next_step_autoreset_does_not_certify_the_terminal_state():
    """Gymnasium's default autoreset ignores the action after a termination; the shield must not certify the
    terminal (violating) state then, nor count an infeasible step there."""
    env = VectorCBFShield(gym.vector.SyncVectorEnv([lambda: gym.make("LaneKeeping-v0")] * 2))
    env.reset(seed=0)
    base = env.env.envs[0].unwrapped
    base._x = np.array([0.5, 0.0, 0.0, 0.0])  # outside the lane: the next step terminates sub-env 0
    _, _, terminated, _, info = env.step(np.zeros((2, 1), dtype=np.float32))
    assert terminated[0] and not terminated[1]
    infeasible_before = env.infeasible_steps.copy()  # sub-env 0 was infeasible outside the lane: counted
    _, _, _, _, info = env.step(np.zeros((2, 1), dtype=np.float32))
    report = info["shield"]
    assert report["solver"][0] == "reset" and report["feasible"][0] and not report["intervened"][0]
    assert report["solver"][1] != "reset"
    np.testing.assert_array_equal(env.infeasible_steps, infeasible_before)  # the reset step adds nothing


def test_each_sub_env_keeps_its_own_solver_state():
    """With OSQP's warm start, a sub-env's actions must not depend on what the other sub-envs did."""
    def run(other_action):
        env = VectorCBFShield(gym.vector.SyncVectorEnv([lambda: gym.make("LinearExploration-v0")] * 3),
                              solver="osqp")
        env.reset(seed=0)
        taken = []
        for k in range(30):
            actions = np.array([[5.0 if (k // 3) % 2 else -5.0], [other_action], [other_action]], dtype=np.float32)
            taken.append(env.step(actions)[4]["shield"]["u_safe"][0].copy())
        return np.array(taken)

    np.testing.assert_array_equal(run(5.0), run(-5.0))


def test_report_rows_are_report_row_for_every_sub_env():
    """The SB3 vector shield's per-sub-env reports, read column by column, against indexing each sub-env."""
    from safe_envs.native_sb3 import make_native_vec_env
    from shields.base import report_row, report_rows
    from shields.integrations.sb3_vec_env import VecCBFShield

    venv = VecCBFShield(make_native_vec_env("LaneKeeping-v0", 6, seed=0))
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, _, _, infos = venv.step(rng.uniform(-0.3, 0.3, size=(6, 1)).astype(np.float32))
        report = venv._reports
        residuals, mismatches, certified = venv.last_monitor
        counts = venv.monitor.counts
        expected = [report_row(report, e, venv.interventions[e], venv.infeasible_steps[e], certified[e],
                               residuals[e], mismatches[e], counts[e]) for e in range(6)]
        got = report_rows(report, venv.interventions, venv.infeasible_steps, certified, residuals, mismatches, counts)
        for want, row, info in zip(expected, got, infos):
            assert list(row) == list(want) == list(info["shield"])
            for key in want:
                for value in (row[key], info["shield"][key]):  # the rows built now, and the step's own
                    assert type(value) is type(want[key])
                    same_nan = key == "model_residual" and np.isnan(value) and np.isnan(want[key])
                    assert same_nan or np.array_equal(value, want[key])
    assert venv.interventions.sum() > 0  # some steps were corrected: the rows differ across sub-envs
