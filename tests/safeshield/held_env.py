"""An env for the Ctrl-C test: ``LaneKeeping-v0`` whose episodes reset with a chosen seed never end.

``gym.make("tests.safeshield.held_env:HeldLaneKeeping-v0")`` imports this module, so spawned workers find it.
With the environment variable :data:`HOLD_SEED` set to ``s``, a reset with seed ``s`` blocks until the process
is interrupted, so the runs of training seed ``s`` cannot finish before a Ctrl-C however fast the machine is,
and the others finish normally; without it the env is ``LaneKeeping-v0``. The variable is outside the
study's configuration, so the resumed command is the same command.
"""

import os
import time

import gymnasium as gym

from safe_envs.lane_keeping import LaneKeepingEnv

HOLD_SEED = "SAFESHIELD_TEST_HOLD_SEED"


class HeldReset(gym.Wrapper):
    """Blocks ``reset(seed=s)`` while ``$SAFESHIELD_TEST_HOLD_SEED == s``; the shields see through it."""

    def reset(self, *, seed=None, options=None):
        held = os.environ.get(HOLD_SEED)
        while held is not None and seed == int(held):
            time.sleep(0.05)  # until SIGINT raises KeyboardInterrupt here
        return self.env.reset(seed=seed, options=options)


def make_held_lane_keeping(**kwargs) -> gym.Env:
    return HeldReset(LaneKeepingEnv(**kwargs))


gym.register("HeldLaneKeeping-v0", entry_point=make_held_lane_keeping, max_episode_steps=400)
