"""The shield works inside stable-baselines3 unchanged (smoke tests: behaviour, not learning)."""

import gymnasium as gym
import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import SubprocVecEnv  # noqa: E402

from shields import CBFShield, ShieldLoggerCallback  # noqa: E402


def make_shielded():
    import safe_envs  # noqa: F401  (registers the envs in a subprocess worker)

    return Monitor(CBFShield(gym.make("LinearExploration-v0")))


@pytest.mark.parametrize("algo", [PPO, pytest.param(SAC, marks=pytest.mark.slow)])
def test_trains_on_a_shielded_env_and_logs_shield_stats(algo, tmp_path):
    env = make_shielded()
    kwargs = {"n_steps": 128, "batch_size": 64} if algo is PPO else {"learning_starts": 50, "batch_size": 32}
    model = algo("MlpPolicy", env, seed=0, device="cpu", **kwargs)
    callback = ShieldLoggerCallback()
    model.learn(total_timesteps=300, callback=callback)
    assert callback.total_violations == 0
    assert callback.total_interventions > 0  # the untrained agent needs the shield
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = algo.load(path, device="cpu")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.slow
def test_subproc_vec_env():
    vec = make_vec_env(make_shielded, n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = PPO("MlpPolicy", vec, n_steps=64, batch_size=64, seed=0, device="cpu")
        model.learn(total_timesteps=128)
        vec.reset()
        _, _, _, infos = vec.step(np.zeros((2, 1), dtype=np.float32))
        assert all("shield" in info for info in infos)
    finally:
        vec.close()
