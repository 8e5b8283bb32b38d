"""``ShieldLoggerCallback``: shield and safety statistics in SB3's logger (TensorBoard, CSV, stdout).

Records, per rollout, ``safety/violations`` (steps with ``info["cost"] == 1``), ``safety/violation_rate``,
``shield/interventions``, ``shield/intervention_rate``, ``shield/mean_correction`` and
``shield/infeasible`` from the ``info`` dicts of the (vectorized) env. Works with or without a shield:
an unshielded run logs zeros for the shield keys, so curves line up. Needs stable-baselines3.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from stable_baselines3 import PPO
    >>> from shields import CBFShield
    >>> model = PPO("MlpPolicy", CBFShield(gym.make("LinearExploration-v0")), n_steps=64, batch_size=32, seed=0)
    >>> callback = ShieldLoggerCallback()
    >>> _ = model.learn(64, callback=callback)
    >>> callback.total_violations, callback.total_interventions > 0  # the shield worked; the keys were logged
    (0, True)
"""

from __future__ import annotations

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as error:  # pragma: no cover - exercised only without the sb3 extra
    raise ImportError("ShieldLoggerCallback needs stable-baselines3: pip install 'safe-cbf-shields[sb3]'") from error

__all__ = ["ShieldLoggerCallback"]


class ShieldLoggerCallback(BaseCallback):
    """Accumulate safety and shield statistics from ``infos`` and record them at each rollout's end."""

    def __init__(self, verbose: int = 0):
        super().__init__(verbose)
        self.total_violations = 0
        self.total_interventions = 0
        self.total_infeasible = 0
        self._reset_window()

    def _reset_window(self) -> None:
        self._steps = 0
        self._violations = 0
        self._interventions = 0
        self._infeasible = 0
        self._correction = 0.0

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            self._steps += 1
            self._violations += int(info.get("cost", 0.0) > 0)
            report = info.get("shield")
            if report is not None:
                self._interventions += int(report["intervened"])
                self._infeasible += int(not report["feasible"])
                self._correction += float(report["correction"])
        return True

    def _on_rollout_end(self) -> None:
        steps = max(self._steps, 1)
        self.total_violations += self._violations
        self.total_interventions += self._interventions
        self.total_infeasible += self._infeasible
        self.logger.record("safety/violations", self._violations)
        self.logger.record("safety/violation_rate", self._violations / steps)
        self.logger.record("safety/total_violations", self.total_violations)
        self.logger.record("shield/interventions", self._interventions)
        self.logger.record("shield/intervention_rate", self._interventions / steps)
        self.logger.record("shield/mean_correction", self._correction / steps)
        self.logger.record("shield/infeasible", self._infeasible)
        self._reset_window()
