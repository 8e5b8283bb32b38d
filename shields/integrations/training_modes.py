"""What an SB3 learner trains on under a shield: the proposed action, the executed one, or a penalty.

A shield changes the action the env executes; the learner still has to be told something about it. The three
choices, as ``safeshield compare --shield-mode`` and in Python:

* ``"proposed"`` (default, SB3's own behaviour): the buffers hold the action the policy proposed. The shield is
  then part of the environment the policy acts in: the transition ``(s, a_proposed) -> s'`` is a sample of
  the shielded MDP, and on-policy gradients stay unbiased, because ``a_proposed`` was drawn from the
  policy. The policy never learns which of its actions were replaced.
* ``"executed"`` (:class:`ExecutedActionCallback`): where the shield intervened, the buffers hold the executed
  action instead.

  - SAC, TD3, DDPG: the replay buffer stores ``(s, a_executed, r, s')``, a true transition of the unshielded
    env. Off-policy learners need no sample from the current policy, so this is sound: the critic learns
    ``Q(s, a_executed)`` and the actor is pulled towards what was executed.
  - PPO, A2C: the rollout buffer stores ``a_executed`` with its log-probability under the rollout policy. The
    policy gradient then treats ``a_executed`` as if the policy had sampled it, which it did not: the update
    is biased (it imitates the shield). This is the option the issue asked to measure beside
    ``"proposed"``, the one that is correct for on-policy learners. Use it knowing that.
* ``"penalty"``: ``"proposed"`` with the shield's ``intervention_penalty`` ``k``: the learner's reward is
  ``r - k ||u_safe - u_nominal||^2`` (the env's own return is still recorded for comparison).

Only steps where the shield intervened change: where it did not, the executed action is the proposed one
after clipping into the bounds, and the proposed (unclipped) sample is kept, as SB3 keeps it.

The callback reads ``info["executed_action"]`` (set by :class:`~shields.ShieldWrapper` and
:class:`~shields.VecCBFShield`: the action sent below the shield, in the shield's own action space) and
``info["shield"]["intervened"]``, and writes into the arrays SB3 is about to store (its ``on_step`` runs
between ``env.step`` and the buffer's ``add``). Tested against SB3's buffers for SAC, TD3, DDPG, PPO and A2C.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from stable_baselines3 import SAC
    >>> from shields import CBFShield
    >>> model = SAC("MlpPolicy", CBFShield(gym.make("LinearExploration-v0")), learning_starts=0, seed=0)
    >>> _ = model.learn(64, callback=ExecutedActionCallback())
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from shields.registry import SHIELD_MODES

__all__ = ["SHIELD_MODES", "ExecutedActionCallback"]



class ExecutedActionCallback(BaseCallback):
    """Put the executed action in SB3's buffers wherever the shield intervened (module docstring).

    ``replaced`` counts the stored actions it replaced. A step with no ``info["executed_action"]`` (no shield
    on the env) raises ``RuntimeError``.
    """

    def __init__(self):
        super().__init__()
        self.replaced = 0

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        missing = [e for e, info in enumerate(infos) if "executed_action" not in info]
        if missing:
            raise RuntimeError("ExecutedActionCallback: no info['executed_action'] from sub-env(s) "
                               f"{missing}: put a shield (ShieldWrapper or VecCBFShield) on the env")
        intervened = np.array([bool(info["shield"]["intervened"]) for info in infos])
        if not intervened.any():
            return True
        executed = np.stack([np.asarray(info["executed_action"], dtype=np.float64).reshape(-1) for info in infos])
        rows = np.flatnonzero(intervened)
        if "buffer_actions" in self.locals:  # off-policy (SAC, TD3, DDPG): the buffer holds actions in [-1, 1]
            stored = self.locals["buffer_actions"]
            scaled = self.model.policy.scale_action(executed)
            stored.reshape(len(infos), -1)[rows] = scaled[rows]
        elif "log_probs" in self.locals:  # on-policy (PPO, A2C): the action and its log-probability
            stored = self.locals["actions"]
            flat = stored.reshape(len(infos), -1)
            flat[rows] = executed[rows]
            with torch.no_grad():
                actions = torch.as_tensor(stored, device=self.model.device)
                _, log_prob, _ = self.model.policy.evaluate_actions(self.locals["obs_tensor"], actions)
            self.locals["log_probs"].copy_(log_prob)
        else:
            raise TypeError(f"ExecutedActionCallback: {type(self.model).__name__} is neither an SB3 off-policy "
                            "nor an on-policy algorithm")
        self.replaced += len(rows)
        return True
