"""The examples run and show the point: the shield removes the random agent's violations."""

import pytest

from examples.shield_demo import Args, main


def test_shield_demo_main():
    rows = main(Args(episodes=2, envs=("LinearExploration-v0", "LaneKeeping-v0"), quiet=True))
    by_key = {(r["env"], r["agent"], r["shield"]): r for r in rows}
    for env_id in ("LinearExploration-v0", "LaneKeeping-v0"):
        assert by_key[(env_id, "random", "none")]["violating_episodes"] > 0
        assert by_key[(env_id, "random", "cbf")]["violating_episodes"] == 0
        assert by_key[(env_id, "random", "cbf")]["interventions"] > 0


def test_shield_demo_rejects_bad_args():
    with pytest.raises(ValueError, match="unknown env"):
        main(Args(envs=("NoSuchEnv-v0",)))
