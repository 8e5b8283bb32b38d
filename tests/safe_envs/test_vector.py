"""The native vector envs (safe_envs.vector): each sub-env bit for bit the single env, in every autoreset mode,
and the batched shield on them."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import safe_envs  # noqa: F401
from shields import VectorCBFShield

KEYS = ("h", "cost", "violation", "t", "diverged")
EXTRA = {"LinearExploration-v0": (), "LaneKeeping-v0": ("disturbance",)}


def native(num_envs, env_id="LinearExploration-v0", **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


def paired(env_id, count, mode, seed, keys, **kwargs):
    """The native vector env and gymnasium's SyncVectorEnv of ``gym.make`` envs, both reset with ``seed``; their
    first observations and info arrays ``keys`` (values and dtypes) checked equal."""
    ours = native(count, env_id, autoreset_mode=mode, **kwargs)
    reference = gym.make_vec(env_id, num_envs=count, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                             **kwargs)
    first, second = ours.reset(seed=seed), reference.reset(seed=seed)
    np.testing.assert_array_equal(first[0], second[0])
    for key in keys:
        np.testing.assert_array_equal(first[1][key], second[1][key])
        assert first[1][key].dtype == second[1][key].dtype, key
    return ours, reference


def assert_same_step(mine, theirs, keys):
    """Two vector steps bit for bit: observations, rewards, ends, the info arrays ``keys`` and their masks, and
    (SAME_STEP) the ended sub-envs' final observations and final infos."""
    for a, b in zip(mine[:4], theirs[:4]):
        np.testing.assert_array_equal(a, b)
    for key in keys:
        np.testing.assert_array_equal(mine[4][key], theirs[4][key], err_msg=key)
        np.testing.assert_array_equal(mine[4][f"_{key}"], theirs[4][f"_{key}"], err_msg=key)
    assert ("final_info" in mine[4]) == ("final_info" in theirs[4])
    if "final_info" in theirs[4]:
        np.testing.assert_array_equal(mine[4]["_final_obs"], theirs[4]["_final_obs"])
        for i in np.flatnonzero(theirs[4]["_final_info"]):
            np.testing.assert_array_equal(mine[4]["final_obs"][i], theirs[4]["final_obs"][i])
            for key in keys:
                np.testing.assert_array_equal(mine[4]["final_info"][key][i], theirs[4]["final_info"][key][i])


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("env_id, scale", [
    ("LinearExploration-v0", 5.0),  # large actions diverge (truncation)
    ("LinearExploration-v0", 1.0),  # small ones reach the time limit
    ("LaneKeeping-v0", 0.1),  # full steering leaves the lane (termination), through the curvature step at 3 s
    ("LaneKeeping-v0", 0.01),
])
def test_every_sub_env_is_the_single_env_bit_for_bit(mode, env_id, scale):
    count = 5
    ours, reference = paired(env_id, count, mode, 7, KEYS + EXTRA[env_id])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(450):
        actions = rng.uniform(-scale, scale, size=(count, 1)).astype(np.float32)
        mine, theirs = ours.step(actions), reference.step(actions)
        assert_same_step(mine, theirs, KEYS + EXTRA[env_id])
        ended += int(np.sum(mine[2] | mine[3]))
    assert ended >= count  # the comparison went through episode ends and resets


def test_disabled_autoreset_needs_the_reset_mask():
    envs = native(3, autoreset_mode=AutoresetMode.DISABLED)
    envs.reset(seed=0)
    done = np.zeros(3, dtype=bool)
    for _ in range(50):
        _, _, terminated, truncated, _ = envs.step(np.full((3, 1), 5.0, dtype=np.float32))
        done |= terminated | truncated
        if done.any():
            break
    assert done.any()
    with pytest.raises(ValueError, match="reset_mask"):
        envs.step(np.zeros((3, 1), dtype=np.float32))
    _, infos = envs.reset(options={"reset_mask": done})
    np.testing.assert_array_equal(infos["_h"], done)
    envs.step(np.zeros((3, 1), dtype=np.float32))


def test_bad_input_is_refused():
    envs = native(2)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        envs.step(np.array([[np.nan], [0.0]], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((3, 1), dtype=np.float32))
    with pytest.raises(ValueError, match="num_envs"):
        native(0)
    with pytest.raises(ValueError, match="seeds"):
        envs.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("env_id, bound, kwargs", [("LinearExploration-v0", 5.0, {}),
                                                    ("LaneKeeping-v0", 0.1, {"terminate_on_violation": False})])
def test_the_batched_shield_works_on_the_native_vector_env(env_id, bound, kwargs):
    violations = {}
    for name in ("bare", "shielded"):
        envs = native(16, env_id, **kwargs)
        if name == "shielded":
            envs = VectorCBFShield(envs)
        envs.reset(seed=0)
        rng = np.random.default_rng(1)
        total = infeasible = 0
        for _ in range(200):
            _, _, _, _, infos = envs.step(rng.uniform(-bound, bound, size=(16, 1)).astype(np.float32))
            total += int(np.sum(infos["violation"]))
            if "shield" in infos:
                infeasible += int(np.sum(~infos["shield"]["feasible"]))
        violations[name] = (total, infeasible)
    assert violations["bare"][0] > 500
    assert violations["shielded"] == (0, 0)


@pytest.mark.parametrize("env_id, bound, kwargs", [("LinearExploration-v0", 5.0, {}), ("LaneKeeping-v0", 0.1, {}),
                                                   ("MultiRobotSwap-v0", 1.0, {"max_episode_steps": 50}),
                                                   ("UrbanCrossing-v0", 4.0, {"scenario": 3, "max_episode_steps": 80})])
def test_the_sb3_adapter_is_dummy_vec_env_bit_for_bit(env_id, bound, kwargs):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from safe_envs.native_sb3 import make_native_vec_env

    count = 4
    ours = make_native_vec_env(env_id, count, seed=3, monitor=False, **kwargs)
    reference = DummyVecEnv([lambda: gym.make(env_id, **kwargs)] * count)
    reference.seed(3)
    np.testing.assert_array_equal(ours.reset(), reference.reset())
    rng = np.random.default_rng(0)
    ended = 0
    size = ours.action_space.shape[0]
    for _ in range(300):
        actions = rng.uniform(-bound, bound, size=(count, size)).astype(np.float32)
        mine, theirs = ours.step(actions), reference.step(actions)
        for a, b in zip(mine[:3], theirs[:3]):
            np.testing.assert_array_equal(a, b)
        for info_a, info_b in zip(mine[3], theirs[3]):
            np.testing.assert_array_equal(info_a["h"], info_b["h"])
            assert ("terminal_observation" in info_a) == ("terminal_observation" in info_b)
            if "terminal_observation" in info_b:
                np.testing.assert_array_equal(info_a["terminal_observation"], info_b["terminal_observation"])
                assert info_a["TimeLimit.truncated"] == info_b["TimeLimit.truncated"]
        ended += int(mine[2].sum())
    assert ended > 0


def test_ppo_trains_on_the_sb3_adapter():
    from stable_baselines3 import PPO

    from safe_envs.native_sb3 import NativeVecEnv, make_native_vec_env

    model = PPO("MlpPolicy", make_native_vec_env("LinearExploration-v0", 8, seed=0), n_steps=32, batch_size=64,
                n_epochs=1, seed=0, device="cpu")
    model.learn(512)
    assert model.num_timesteps == 512 and len(model.ep_info_buffer) > 0
    with pytest.raises(ValueError, match="SAME_STEP"):
        NativeVecEnv(native(2))


def test_final_obs_is_one_observation_per_sub_env_when_all_end_at_once():
    """Every sub-env truncated in the same step: ``final_obs`` stays ``(E,)`` of observations (a list of equal
    arrays must not become a 2-D object array, which SB3 cannot turn into a tensor)."""
    from gymnasium.vector import AutoresetMode

    envs = gym.make_vec("LinearExploration-v0", num_envs=4, vectorization_mode="vector_entry_point",
                        autoreset_mode=AutoresetMode.SAME_STEP, max_episode_steps=3)
    envs.reset(seed=0)
    for _ in range(3):
        _, _, _, truncated, info = envs.step(np.zeros((4, 1), dtype=np.float32))
    assert truncated.all() and info["final_obs"].shape == (4,)
    for observation in info["final_obs"]:
        assert observation.dtype == np.float32 and observation.shape == (2,)


def test_row_dots_rounds_as_the_barriers_own_value_and_alike_for_one_state_and_a_batch():
    """The env's h (row_dots) is b.value(x) bit for bit for general normals (n < 8), and a batch of states is each
    state alone: what keeps the native vector env the single env bit for bit beyond the box's unit normals."""
    from safe_envs.base import row_dots
    from safe_envs.spec import AffineBarrier

    rng = np.random.default_rng(1)
    for n in range(1, 8):
        barriers = [AffineBarrier(f"b{i}", c=rng.normal(size=n), d=float(rng.normal())) for i in range(5)]
        normals = np.array([b.c for b in barriers])
        offsets = np.array([b.d for b in barriers])
        states = rng.normal(size=(300, n)) * rng.choice([1e-3, 1.0, 1e3], size=(300, 1))
        batch = row_dots(normals, states) + offsets
        for x, row in zip(states, batch):
            np.testing.assert_array_equal(row_dots(normals, x) + offsets, [b.value(x) for b in barriers])
            np.testing.assert_array_equal(row, row_dots(normals, x) + offsets)


def test_the_single_envs_plain_float_paths_are_the_numpy_ones_bit_for_bit():
    """What the single envs compute in plain floats (the barriers' values, the violation flag) or by their own formula
    (the start draw) is the numpy computation the native vector env makes, bit for bit, signed zeros and NaN
    included; the summation in reverse order is not (so the comparison can fail)."""
    from safe_envs.base import any_negative, float_row_values, row_dots, uniform_box

    rng = np.random.default_rng(2)
    reversed_differs = False
    for n in range(1, 8):
        normals = rng.normal(size=(4, n)) * 10.0 ** rng.integers(-6, 7, size=(4, n))
        normals[0, :] = 0.0
        normals[0, 0] = -1.0  # a unit normal: -0.0 products where x is 0
        offsets = rng.normal(size=4)
        offsets[0] = 0.0
        rows = list(zip(normals.tolist(), offsets.tolist()))
        for _ in range(400):
            x = rng.normal(size=n) * 10.0 ** rng.integers(-6, 7, size=n)
            x[rng.random(n) < 0.2] = 0.0
            expected = row_dots(normals, x) + offsets
            got = float_row_values(rows, x.tolist())
            assert got.tobytes() == expected.tobytes(), (n, x)
            backwards = [sum_in_reverse(c, x.tolist()) + d for c, d in rows]
            reversed_differs |= np.array(backwards).tobytes() != expected.tobytes()
    assert reversed_differs
    for values in ([0.5, -0.0], [0.0, -1e-300], [np.nan, 1.0], [np.nan, -1.0], [1.0] * 17 + [-2.0], [1.0] * 20,
                   [[1.0, 2.0], [3.0, -4.0]]):
        h = np.array(values)
        assert any_negative(h) == bool((h < 0.0).any()), values
    for seed in range(50):
        high = rng.uniform(0.0, 3.0, size=int(rng.integers(1, 6)))
        drawn, reference = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(20):
            assert uniform_box(drawn, -high, high).tobytes() == reference.uniform(-high, high).tobytes()


def sum_in_reverse(normal, x):
    total = 0.0
    for c_k, x_k in reversed(list(zip(normal, x))):
        total += c_k * x_k
    return total


SWAP_KEYS = KEYS + ("positions", "relative_measurements", "confidence", "measurement_errors", "agent_rewards")


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("direction", ["harmful", "random"])
def test_the_swap_is_the_single_env_bit_for_bit(mode, direction):
    """MultiRobotSwap-v0's native vector env against SyncVectorEnv: observations, rewards, ends and every info
    array (measurements drawn from each sub-env's own generator in "random" mode), through episode ends."""
    count = 3
    ours, reference = paired("MultiRobotSwap-v0", count, mode, 7, SWAP_KEYS, error_direction=direction,
                             max_episode_steps=40)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(100):
        actions = rng.uniform(-1.0, 1.0, size=(count, 10)).astype(np.float32)
        mine, theirs = ours.step(actions), reference.step(actions)
        assert_same_step(mine, theirs, SWAP_KEYS)
        ended += int(np.sum(mine[2] | mine[3]))
    assert ended >= 2 * count  # two episode ends per sub-env
    specs = ours.get_attr("safety")
    np.testing.assert_array_equal(specs[0].measurements.relative, mine[4]["relative_measurements"][0])


def test_vector_shield_on_the_native_swap_keeps_every_robot_apart_and_the_bare_swap_does_not():
    count, steps = 4, 120
    shielded = VectorCBFShield(native(count, "MultiRobotSwap-v0"))
    bare = native(count, "MultiRobotSwap-v0")
    violations = {}
    for name, env in (("shielded", shielded), ("bare", bare)):
        env.reset(seed=0)
        positions = env.unwrapped.states.reshape(count, 5, 2)
        total = 0
        for _ in range(steps):  # every robot straight at its goal across the centre
            heading = np.clip(3.0 * (-env.unwrapped.single.start - positions), -1, 1)
            _, _, _, _, info = env.step(heading.reshape(count, 10).astype(np.float32))
            positions = env.unwrapped.states.reshape(count, 5, 2)
            total += int(np.sum(info["violation"]))
        violations[name] = total
    # 4 sub-envs x 120 steps each way
    assert violations["shielded"] == 0 and violations["bare"] > 0, violations


URBAN_KEYS = KEYS + ("vehicle_2_visible", "vehicle_2_in_lane", "agent_states")


def assert_same_spec(mine, theirs):
    """Two SafetySpecs field by field, arrays bit for bit (the barriers, their offsets ahead, the sensed agents)."""
    np.testing.assert_array_equal(mine.state, theirs.state)
    assert mine.time == theirs.time and mine.measurements is None and theirs.measurements is None
    for a, b in zip(mine.barriers + mine.agents, theirs.barriers + theirs.agents, strict=True):
        assert type(a) is type(b)
        fields_a, fields_b = vars(a), vars(b)
        assert fields_a.keys() == fields_b.keys()
        for key in fields_a:
            np.testing.assert_array_equal(fields_a[key], fields_b[key], err_msg=key)
    assert len(mine.barriers) == len(theirs.barriers)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_the_urban_crossing_is_the_single_env_bit_for_bit(mode, scenario):
    """UrbanCrossing-v0's native vector env against SyncVectorEnv in each scenario (3: the (4.41) agent's RK4 over
    arrays): observations, rewards, crashes, every info array, and each sub-env's safety spec (the oracle's moving
    barriers with d_next, vehicle 2's from first sight, the sensed agents), through crashes and resets."""
    count = 4
    ours, reference = paired("UrbanCrossing-v0", count, mode, 5, URBAN_KEYS, scenario=scenario,
                             max_episode_steps=60)
    rng = np.random.default_rng(0)
    ended = crashed = guarded = 0
    for _ in range(160):
        throttle = rng.uniform(-1.0, 4.0, size=(count, 1))  # mostly forward: the ego crashes, then resets
        mine, theirs = ours.step(throttle.astype(np.float32)), reference.step(throttle.astype(np.float32))
        assert_same_step(mine, theirs, URBAN_KEYS)
        for spec_a, spec_b in zip(ours.get_attr("safety"), reference.get_attr("safety"), strict=True):
            assert_same_spec(spec_a, spec_b)
            guarded += len(spec_a.barriers) == 2
        ended += int(np.sum(mine[2] | mine[3]))
        crashed += int(np.sum(mine[2]))
    assert ended >= 2 * count and crashed > 0  # through crashes (terminations) and time limits
    assert (guarded > 0) == (scenario != 3)  # vehicle 2's headway was listed in the scenarios that have it


def test_the_urban_crossing_has_no_static_barriers():
    envs = native(2, "UrbanCrossing-v0")
    with pytest.raises(AttributeError, match="move"):
        _ = envs.unwrapped.barriers
    with pytest.raises(AttributeError, match="no barrier offsets"):
        _ = envs.unwrapped.barrier_offsets
    with pytest.raises(AttributeError):
        envs.get_attr("barriers")
    assert envs.get_attr("x_min") == (3.5, 3.5)
    with pytest.raises(AttributeError, match="known"):
        envs.get_attr("_y3")


@pytest.mark.parametrize("scenario", [1, 3])
def test_vector_shield_on_the_native_urban_crossing_is_the_sync_one_and_the_bare_ego_crashes(scenario):
    """VectorCBFShield on the native env answers as on SyncVectorEnv, bit for bit (it reads the same specs), with 0
    crashes; the bare ego under the same mostly-full-throttle agent crashes."""
    count, steps = 6, 250
    results = {}
    for name in ("native", "sync", "bare"):
        envs = (gym.make_vec("UrbanCrossing-v0", num_envs=count, vectorization_mode="sync", scenario=scenario)
                if name == "sync" else native(count, "UrbanCrossing-v0", scenario=scenario))
        if name != "bare":
            envs = VectorCBFShield(envs)
        envs.reset(seed=0)
        rng = np.random.default_rng(1)
        observations, crashes, infeasible = [], 0, 0
        for step in range(steps):
            actions = rng.uniform(-4.0, 4.0, size=(count, 1)) if step % 3 == 0 else np.full((count, 1), 4.0)
            obs, _, _, _, info = envs.step(actions.astype(np.float32))
            observations.append(obs)
            crashes += int(np.sum(info["violation"]))
            infeasible += int(np.sum(~info["shield"]["feasible"])) if "shield" in info else 0
        results[name] = (crashes, infeasible, np.array(observations))
    np.testing.assert_array_equal(results["native"][2], results["sync"][2])
    assert results["native"][:2] == (0, 0) and results["sync"][:2] == (0, 0)
    assert results["bare"][0] >= count  # 6 sub-envs x 250 steps: every bare sub-env crashed at least once


@pytest.mark.parametrize("schedule", [((0.0, 0.0), (3.0, 0.1)), ((0.5, 0.2), (1.0, -0.3), (1.05, 0.05)),
                                      ((-1.0, 0.4),), ((2.0, -0.1), (2.000000000001, 0.3))])
def test_the_lane_vector_envs_curvature_is_the_single_envs_schedule(schedule):
    """Every step's d(t), start times on the step grid, before 0 and 1e-12 apart included."""
    venv = gym.make_vec("LaneKeeping-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        disturbance_schedule=schedule).unwrapped
    params = venv.single.params
    steps = np.arange(0, 200)
    expected = np.array([params.disturbance_at(float(k) * venv.dt) for k in steps])
    assert np.array_equal(venv._disturbance(steps), expected)
    assert len(np.unique(expected)) >= (2 if len(schedule) > 1 or schedule[0][0] > 0 else 1)  # the schedule moves
