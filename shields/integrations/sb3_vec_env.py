"""``VecCBFShield``: the batched CBF shield (:mod:`shields.vector.batch_cbf`) for SB3 vector envs. Needs
stable-baselines3.

Example:
    >>> from stable_baselines3.common.env_util import make_vec_env
    >>> import safe_envs
    >>> venv = VecCBFShield(make_vec_env("LaneKeeping-v0", n_envs=4))
    >>> obs = venv.reset()
    >>> obs, rewards, dones, infos = venv.step(venv.action_space.sample()[None].repeat(4, axis=0))
    >>> sorted(infos[0]["shield"])[:3]
    ['certified', 'correction', 'feasible']
"""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import numpy as np

try:
    from stable_baselines3.common.vec_env import VecEnvWrapper
except ImportError as error:  # pragma: no cover - exercised only without the sb3 extra
    raise ImportError("VecCBFShield needs stable-baselines3: pip install 'safe-cbf-shields[sb3]'") from error

from safe_envs.validation import ActionCheck
from shields.base import BatchShieldReport, report_rows
from shields.core.errors import InvalidActionError
from shields.core.types import Kernel, Solver
from shields.monitor import BatchMonitor
from shields.transforms import require_unwrapped_actions
from shields.vector.batch_cbf import NativeBarriers, batch_filter

__all__ = ["VecCBFShield"]


def _vector_env_below(venv):
    """The gymnasium vector env under ``venv``'s SB3 wrappers (a :class:`~safe_envs.native_sb3.NativeVecEnv`'s),
    or ``None``."""
    while venv is not None:
        if hasattr(venv, "vector_env"):
            return venv.vector_env
        venv = getattr(venv, "venv", None)
    return None


class VecCBFShield(VecEnvWrapper):
    """The CBF shield for an SB3 ``VecEnv``: same arguments and ``info["shield"]`` keys as :class:`~shields.CBFShield`.

    Args:
        venv: the vector env (every sub-env exposing ``safety`` and a shared linear ``model``).
        alpha, solver, slack_weight, backup_action, keep: as for :class:`~shields.CBFShield`.
        kernel: as for :class:`~shields.VectorCBFShield`.
    """

    def __init__(self, venv, alpha=None, solver: Solver = "auto", slack_weight: float = 1e6, backup_action=None,
                 keep="auto", kernel: Kernel = "auto"):
        super().__init__(venv)
        if not isinstance(venv.action_space, gym.spaces.Box):
            raise TypeError(f"VecCBFShield needs a Box action space, got {venv.action_space}")
        require_unwrapped_actions(venv.action_space, [base.action_space for base in venv.get_attr("unwrapped")],
                                  "VecCBFShield")
        self.batch, self.certificate = batch_filter(venv.get_attr("model"), venv.action_space, alpha, solver,
                                                    slack_weight, backup_action, venv.get_attr, keep, "VecCBFShield",
                                                    kernel)
        self.action_check = ActionCheck("VecCBFShield", venv.action_space, InvalidActionError)
        self.interventions = np.zeros(venv.num_envs, dtype=np.int64)
        self.infeasible_steps = np.zeros(venv.num_envs, dtype=np.int64)
        self._reports: BatchShieldReport | None = None
        self._certified = np.zeros(venv.num_envs, dtype=bool)
        self._native = NativeBarriers.of(_vector_env_below(venv), self.batch)
        self.monitor = BatchMonitor(venv.get_attr("model")[0], venv.num_envs)
        self._states: np.ndarray | None = None

    def reset(self):
        self.batch.reset()
        self.monitor.reset()
        return self.venv.reset()

    def step_async(self, actions) -> None:
        u = self.action_check.batch(actions)
        if self._native is not None:  # a native vector env (NativeVecEnv): states and barriers as arrays
            states = self._native.core.states.copy()
            u_safe, report, self._certified = self._native.certify(u, None, self.certificate)
        else:
            specs = self.venv.get_attr("safety")
            states = np.stack([spec.state for spec in specs])
            u_safe, report = self.batch.certify_batch(states, u, [spec.barriers for spec in specs])
            self._certified = self.certificate.holds_batch(states, specs)
        self.interventions += report["intervened"]
        self.infeasible_steps += ~report["feasible"]
        self._reports = report
        self._states = states
        self.venv.step_async(u_safe.reshape((len(u_safe),) + self.action_space.shape))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.batch.reset_envs(np.flatnonzero(dones))  # SB3 resets a done sub-env within the step
        report = self._reports
        if report is None:
            raise RuntimeError("VecCBFShield: step_wait() before step_async()")
        executed = report["u_safe"].reshape((len(infos),) + self.action_space.shape)
        # SB3 resets a done sub-env within the step: its state now is the reset's, not the transition's
        moved = ~np.asarray(dones, dtype=bool)
        after = (self._native.core.states if self._native is not None
                 else np.stack([spec.state for spec in self.venv.get_attr("safety")]))
        residuals, mismatches, certified = self.monitor.update(cast(np.ndarray, self._states), report["u_safe"],
                                                               after, moved, self._certified)
        self.monitor.reset(np.flatnonzero(dones))
        self.last_monitor = (residuals, mismatches, certified)  # this step's monitor columns
        rows = report_rows(report, self.interventions, self.infeasible_steps, certified, residuals, mismatches,
                           self.monitor.counts)
        for info, row, action in zip(infos, rows, executed):
            info["shield"] = row
            info["executed_action"] = action
        return obs, rewards, dones, infos
