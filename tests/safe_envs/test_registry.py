"""Every registered env passes Gymnasium's and SB3's checkers, seeds deterministically and renders."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safe_envs
from tests.conftest import ENV_IDS, rollout


def test_all_seven_envs_registered():
    assert set(ENV_IDS) == {"LaneKeeping-v0", "LinearExploration-v0", "UrbanCrossing-v0", "MultiRobotSwap-v0",
                            "HighwayIntersection-v0", "SafePendulum-v0", "UnicycleObstacles-v0"}
    safe_envs.register_envs()  # registering twice is a no-op
    for env_id in ENV_IDS:
        assert gym.spec(env_id).max_episode_steps > 0


def test_gymnasium_check_env(env_id):
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    check_env(gym.make(env_id, render_mode="rgb_array"))  # with its wrappers (SafePendulum-v0's safety wrapper)


def test_sb3_check_env(env_id):
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_env_checker.check_env(gym.make(env_id), warn=False)


def test_namespaced_id_imports_the_package():
    env = gym.make("safe_envs:LinearExploration-v0")
    assert env.unwrapped.model.A.shape == (2, 2)


def test_same_seed_gives_bit_identical_trajectories(env_id):
    def run():
        env = gym.make(env_id)
        env.action_space.seed(7)
        return rollout(env, lambda obs: env.action_space.sample(), seed=3, steps=60)

    first, second = run(), run()
    for a, b in zip(first[:3], second[:3]):
        np.testing.assert_array_equal(a, b)
    for info_a, info_b in zip(first[3], second[3]):
        np.testing.assert_array_equal(info_a["h"], info_b["h"])


def test_different_seeds_differ_where_the_start_is_random():
    a = gym.make("LinearExploration-v0").reset(seed=0)[0]
    b = gym.make("LinearExploration-v0").reset(seed=1)[0]
    assert not np.array_equal(a, b)


def test_info_keys_and_types(env_id):
    env = gym.make(env_id)
    env.action_space.seed(0)
    _, info = env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = env.step(env.action_space.sample())
    assert info["h"].dtype == np.float64 and info["h"].ndim == 1
    assert info["cost"] in (0.0, 1.0)
    assert info["violation"] == (info["cost"] == 1.0) == bool(np.any(info["h"] < 0))
    assert env.observation_space.dtype == np.float32 and env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, -env.action_space.high)


def test_render_rgb_array_frames(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 2  # something is drawn


def test_record_video_writes_an_mp4_with_the_episode_frames(env_id, tmp_path):
    """moviepy is in the test extra: the video is written, with one frame per render (moviepy's encoder may
    drop the last one: measured 10 of 11 on every env)."""
    import imageio_ffmpeg

    env = gym.wrappers.RecordVideo(gym.make(env_id, render_mode="rgb_array"), str(tmp_path),
                                   episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    for _ in range(10):
        env.step(env.action_space.sample())
    recorded = len(env.recorded_frames)
    height, width = env.render().shape[:2]
    env.close()
    video = tmp_path / "rl-video-episode-0.mp4"
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert recorded == 11 and 10 <= frames <= recorded
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert tuple(meta["size"]) == (width, height)


def test_safety_spec_matches_info_h_for_static_barriers():
    for env_id in ("LaneKeeping-v0", "LinearExploration-v0", "MultiRobotSwap-v0"):
        env = gym.make(env_id)
        _, info = env.reset(seed=0)
        spec = env.unwrapped.safety
        np.testing.assert_allclose(spec.values(), info["h"], rtol=0, atol=1e-12)


def test_action_with_nan_raises_and_out_of_bounds_is_clipped():
    env = gym.make("LinearExploration-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, dtype=np.float32))
    base = env.unwrapped
    x0 = base.safety.state
    env.step(np.array([1e6], dtype=np.float32))
    expected = base.model.step(x0, np.array([base.params.u_max]))
    np.testing.assert_allclose(base.safety.state, expected, rtol=1e-12)
