"""rl-zoo3 with a shield as ``env_wrapper``: a real ``train`` (tiny budget) and ``enjoy`` on docs/zoo/ppo.yml."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HYPERPARAMS = ROOT / "docs" / "zoo" / "ppo.yml"


def zoo(script: str, *args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", f"rl_zoo3.{script}", "--algo", "ppo", "--env", "LaneKeeping-v0",
                             "--gym-packages", "safe_envs", *args], capture_output=True, text=True, cwd=ROOT,
                            timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result


@pytest.mark.slow
def test_rl_zoo3_trains_and_enjoys_a_shielded_env(tmp_path):
    from rl_zoo3.utils import create_test_env, get_saved_hyperparams
    from stable_baselines3 import PPO

    from shields import CBFShield

    zoo("train", "--conf-file", str(HYPERPARAMS), "-n", "1024", "--log-folder", str(tmp_path), "--seed", "0")
    run = tmp_path / "ppo" / "LaneKeeping-v0_1"
    assert (run / "LaneKeeping-v0.zip").is_file()
    enjoyed = zoo("enjoy", "--folder", str(tmp_path), "--exp-id", "1", "-n", "400", "--no-render", "--deterministic")
    assert "Episode Reward" in enjoyed.stdout

    # the env enjoy builds from the saved config: the shield is on it, and it acts
    hyperparams, stats_path = get_saved_hyperparams(str(run / "LaneKeeping-v0"))
    assert hyperparams["env_wrapper"] == ["shields.CBFShield"]
    venv = create_test_env("LaneKeeping-v0", n_envs=1, stats_path=stats_path, seed=0, log_dir=None,
                           should_render=False, hyperparams=hyperparams)
    assert isinstance(venv.envs[0], CBFShield)
    model = PPO.load(run / "LaneKeeping-v0.zip", device="cpu")
    obs, violations, reports = venv.reset(), 0, 0
    for _ in range(400):
        action, _ = model.predict(obs, deterministic=False)
        obs, _, _, infos = venv.step(np.asarray(action))
        violations += infos[0]["violation"]
        reports += "shield" in infos[0]
    assert violations == 0 and reports == 400
