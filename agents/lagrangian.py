"""PPO-Lagrangian (Ray, Achiam & Amodei 2019), with the PID multiplier of Stooke, Achiam & Abbeel (2020) as an option.

The constrained MDP: maximize the expected return subject to the expected episode cost ``J_c <= d``
(``cost_limit``, per episode, Safety-Gymnasium's convention). The Lagrangian ``J_r - lambda (J_c - d)`` is
maximized in the policy and minimized in ``lambda >= 0``:

* **the policy step** is SB3's PPO on the advantage ``(A_r - lambda A_c) / (1 + lambda)``: ``A_r`` PPO's own GAE
  on the reward, ``A_c`` the same GAE on the cost with a cost critic of its own (an MLP of the policy's
  architecture, trained on the cost returns by its own Adam). The division keeps the advantage's scale as
  ``lambda`` grows (Ray et al.'s implementation; PPO normalizes each minibatch's advantage anyway);
* **the multiplier step**, once per rollout, from the mean cost of the episodes that ended in it (none ended:
  no step): gradient ascent, ``lambda <- max(0, lambda + lr (J_c - d))`` (default), or PID,
  ``lambda = max(0, kp e + I + kd max(0, J_c - J_c_prev))``, ``I <- max(0, I + ki e)``, ``e = J_c - d``.

The cost is ``info["cost"]`` of every step (every env of :mod:`safe_envs` gives it); an env without it is a
``KeyError`` naming it at the first step. A step truncated by a time limit ends the cost's GAE there (no bootstrap
on the cost: it counts the episode's cost as the limit saw it).

Logged each rollout: ``lagrangian/lambda``, ``lagrangian/episode_cost`` (the mean used), and
``lagrangian/cost_value_loss``. It saves, loads and predicts as PPO does; ``lagrange_multiplier`` is the current
``lambda``.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from agents import PPOLagrangian
    >>> model = PPOLagrangian("MlpPolicy", gym.make("LinearExploration-v0"), cost_limit=5.0, n_steps=64, seed=0)
    >>> model.lagrange_multiplier
    0.0
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from torch import nn

__all__ = ["PPOLagrangian", "LagrangeMultiplier"]


class LagrangeMultiplier:
    """``lambda >= 0``, updated from an episode cost against ``cost_limit`` (module docstring).

    Args:
        cost_limit: ``d``, the budget of expected cost per episode.
        initial: ``lambda`` at the start (>= 0).
        lr: the gradient ascent's step.
        pid: ``(kp, ki, kd)`` for the PID update (Stooke et al. 2020); ``None``: gradient ascent.
    """

    def __init__(self, cost_limit: float, initial: float = 0.0, lr: float = 0.05, pid: tuple | None = None):
        values = {"cost_limit": cost_limit, "initial": initial, "lr": lr}
        for name, value in values.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"PPOLagrangian: {name} must be a finite number >= 0, got {value!r}")
        if pid is not None:
            if len(pid) != 3 or not all(isinstance(g, (int, float)) and math.isfinite(g) and g >= 0 for g in pid):
                raise ValueError(f"PPOLagrangian: pid must be (kp, ki, kd), finite and >= 0, got {pid!r}")
        self.cost_limit, self.lr = float(cost_limit), float(lr)
        self.pid = None if pid is None else tuple(float(g) for g in pid)
        self.value = float(initial)
        self.integral = float(initial)  # the PID's integral term starts where lambda does
        self.previous_cost: float | None = None

    def update(self, episode_cost: float) -> float:
        """The new ``lambda`` after an episode cost ``J_c`` (the mean over the rollout's episodes)."""
        error = episode_cost - self.cost_limit
        if self.pid is None:
            self.value = max(0.0, self.value + self.lr * error)
        else:
            kp, ki, kd = self.pid
            self.integral = max(0.0, self.integral + ki * error)
            rise = 0.0 if self.previous_cost is None else max(0.0, episode_cost - self.previous_cost)
            self.value = max(0.0, kp * error + self.integral + kd * rise)
        self.previous_cost = float(episode_cost)
        return self.value


class _CostTap(VecEnvWrapper):
    """Records each step's ``info["cost"]`` and the episodes' costs as PPO's rollout steps the vec env."""

    def __init__(self, venv: VecEnv, costs: list, running: np.ndarray, ended: list):
        super().__init__(venv)
        self.costs, self.running, self.ended = costs, running, ended

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        try:
            cost = np.array([float(info["cost"]) for info in infos])
        except KeyError:
            raise KeyError("PPOLagrangian needs info['cost'] at every step (the safety cost, e.g. 1.0 on a "
                           "violation); this env gives none") from None
        self.costs.append(cost)
        self.running += cost
        for index in np.flatnonzero(dones):
            self.ended.append(float(self.running[index]))
            self.running[index] = 0.0
        return obs, rewards, dones, infos


class PPOLagrangian(PPO):
    """SB3's PPO with a cost critic and a Lagrange multiplier (module docstring).

    Args (beside PPO's):
        cost_limit: ``d``, the expected cost per episode allowed (``info["cost"]`` summed over an episode).
        lagrangian_lr: the multiplier's gradient-ascent step (per rollout, per unit of cost).
        initial_lambda: ``lambda`` at the start.
        pid: ``(kp, ki, kd)``: the PID multiplier instead of gradient ascent.
        cost_value_epochs: epochs of the cost critic's regression per rollout (minibatches of ``batch_size``).
    """

    def __init__(self, policy, env, cost_limit: float = 25.0, lagrangian_lr: float = 0.05,
                 initial_lambda: float = 0.0, pid: tuple | None = None, cost_value_epochs: int = 5,
                 _init_setup_model: bool = True, **kwargs: Any):
        self.multiplier = LagrangeMultiplier(cost_limit, initial_lambda, lagrangian_lr, pid)
        self.cost_limit = float(cost_limit)
        self.cost_value_epochs = int(cost_value_epochs)
        self._step_costs: list = []
        self._ended_costs: list = []
        self._running_costs: np.ndarray | None = None
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    @property
    def lagrange_multiplier(self) -> float:
        """The current ``lambda``."""
        return self.multiplier.value

    def _setup_model(self) -> None:
        super()._setup_model()
        size = int(np.prod(self.observation_space.shape))
        net_arch = self.policy_kwargs.get("net_arch", None) if self.policy_kwargs else None
        hidden = net_arch.get("vf", [64, 64]) if isinstance(net_arch, dict) else (net_arch or [64, 64])
        layers: list = []
        for width in hidden:
            layers += [nn.Linear(size, width), nn.Tanh()]
            size = width
        self.cost_value_net = nn.Sequential(*layers, nn.Linear(size, 1)).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_value_net.parameters(), lr=3e-4)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "cost_value_net", "cost_optimizer"], variables

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_step_costs", "_ended_costs", "_running_costs"]

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps: int) -> bool:
        if self._running_costs is None or len(self._running_costs) != env.num_envs:
            self._running_costs = np.zeros(env.num_envs)
        self._step_costs, self._ended_costs = [], []
        tapped = _CostTap(env, self._step_costs, self._running_costs, self._ended_costs)
        done = super().collect_rollouts(tapped, callback, rollout_buffer, n_rollout_steps)
        self._last_dones = np.asarray(self._last_episode_starts, dtype=bool)
        return done

    def _cost_values(self, obs: np.ndarray) -> np.ndarray:
        with th.no_grad():
            flat = th.as_tensor(obs.reshape(len(obs), -1), dtype=th.float32, device=self.device)
            return self.cost_value_net(flat).cpu().numpy().reshape(-1)

    def _cost_advantages(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A_c, R_c)``, each ``(n_steps, n_envs)``: GAE on the rollout's costs with the cost critic."""
        buffer = self.rollout_buffer
        costs = np.stack(self._step_costs)  # (n_steps, n_envs)
        steps, envs = costs.shape
        values = self._cost_values(buffer.observations.reshape(steps * envs, -1)).reshape(steps, envs)
        last = self._cost_values(np.asarray(self._last_obs).reshape(envs, -1))
        advantages = np.zeros_like(costs)
        running = np.zeros(envs)
        for t in reversed(range(steps)):
            if t == steps - 1:
                not_done, following = 1.0 - self._last_dones.astype(float), last
            else:
                not_done, following = 1.0 - buffer.episode_starts[t + 1], values[t + 1]
            delta = costs[t] + self.gamma * following * not_done - values[t]
            running = delta + self.gamma * self.gae_lambda * not_done * running
            advantages[t] = running
        return advantages, advantages + values

    def train(self) -> None:
        advantages, returns = self._cost_advantages()
        lam = self.multiplier.value
        self.rollout_buffer.advantages = (self.rollout_buffer.advantages - lam * advantages) / (1.0 + lam)
        super().train()
        self.logger.record("lagrangian/cost_value_loss", self._fit_cost_critic(returns))
        if self._ended_costs:
            episode_cost = float(np.mean(self._ended_costs))
            self.multiplier.update(episode_cost)
            self.logger.record("lagrangian/episode_cost", episode_cost)
        self.logger.record("lagrangian/lambda", self.multiplier.value)

    def _fit_cost_critic(self, returns: np.ndarray) -> float:
        """Regress the cost critic on the rollout's cost returns; the last epoch's mean loss."""
        obs = th.as_tensor(self.rollout_buffer.observations.reshape(returns.size, -1), dtype=th.float32,
                           device=self.device)
        target = th.as_tensor(returns.reshape(-1), dtype=th.float32, device=self.device)
        size = int(self.batch_size) if self.batch_size else returns.size
        loss_value = 0.0
        for _ in range(self.cost_value_epochs):
            order = th.randperm(returns.size, device=self.device)
            losses = []
            for start in range(0, returns.size, size):
                index = order[start:start + size]
                loss = nn.functional.mse_loss(self.cost_value_net(obs[index]).reshape(-1), target[index])
                self.cost_optimizer.zero_grad()
                loss.backward()
                self.cost_optimizer.step()
                losses.append(loss.item())
            loss_value = float(np.mean(losses))
        return loss_value
