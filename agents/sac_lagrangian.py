"""SAC-Lagrangian: SB3's SAC with a cost Q-critic pair and a learned ``log lambda`` (the off-policy constrained-RL
baseline; Ha et al. 2020, and the Lagrangian SAC of Safety-Gymnasium's and OmniSafe's benchmarks).

The constrained MDP is :mod:`agents.lagrangian`'s: expected episode cost ``J_c <= d`` (``cost_limit``). An
off-policy learner sees single transitions, not episodes, so the budget is spread over the episode: ``d / T`` per
step, ``T`` the episode length (``episode_length``, by default the env's ``spec.max_episode_steps``).

* **The cost critics** (a pair of the reward critics' architecture, with targets) learn the Q-function of the
  *excess cost* ``c - d / T`` under the current policy, the pessimistic (larger) target of the pair:
  ``Q_c(s, a) = c - d/T + gamma (1 - done) max_i Q_c_i'(s', a')``, ``a' ~ pi(s')``.
  ``Q_c(s, pi(s)) <= 0`` then says that from ``s`` on the policy spends no more than the budget of the steps left
  (discounted alike). The usual threshold ``(d/T)(1 - gamma^T)/(1 - gamma)`` on the mean ``Q_c`` over the
  replay's states compares late states, which have few steps left to pay, against a whole episode's budget.
  On a short episode that never binds. Shifting the cost by the per-step budget compares each state with the
  steps it has left.
* **The actor** minimizes ``alpha log pi - min_i Q_r_i + lambda max_i Q_c_i``, all at ``a ~ pi(s)``.
* **The multiplier** ``lambda = exp(log_lambda)`` ascends the constraint's violation. Each gradient step
  minimizes ``-lambda * mean_s Q_c(s, pi(s))`` (detached) by Adam on ``log_lambda``
  (``lagrangian_lr``), so ``lambda`` grows while the policy overspends and shrinks while it underspends.

The cost is ``info["cost"]`` of every step, stored in the replay buffer beside the reward
(:class:`CostReplayBuffer`); an env without it is a ``KeyError`` naming it at the first step. Logged each
training call: ``lagrangian/lambda``, ``lagrangian/episode_cost`` (the mean cost of the episodes that ended since
the last log) and ``lagrangian/cost_value_loss``. It saves, loads and predicts as SAC does; ``lagrange_multiplier``
is the current ``lambda``.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from agents import SACLagrangian
    >>> model = SACLagrangian("MlpPolicy", gym.make("LinearExploration-v0"), cost_limit=5.0, seed=0)
    >>> model.per_step_budget  # 5 per episode over LinearExploration-v0's 200 steps
    0.025
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional

__all__ = ["CostReplayBuffer", "CostReplayBufferSamples", "SACLagrangian"]


class CostReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` with each transition's cost."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    costs: th.Tensor
    discounts: th.Tensor | None = None


class CostReplayBuffer(ReplayBuffer):
    """SB3's replay buffer that also keeps every transition's ``info["cost"]``."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.costs = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)

    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        try:
            self.costs[self.pos] = np.array([float(info["cost"]) for info in infos], dtype=np.float32)
        except KeyError:
            raise KeyError("SACLagrangian needs info['cost'] at every step (the safety cost, e.g. 1.0 on a "
                           "violation); this env gives none") from None
        super().add(obs, next_obs, action, reward, done, infos)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> CostReplayBufferSamples:
        # SB3's sampling, with the same sub-env indices for the costs
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :]
        else:
            next_obs = self.next_observations[batch_inds, env_indices, :]
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            self._normalize_obs(next_obs, env),
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
            self.costs[batch_inds, env_indices].reshape(-1, 1),
        )
        return CostReplayBufferSamples(*tuple(map(self.to_torch, data)))


class SACLagrangian(SAC):
    """SB3's SAC with a cost critic pair and a learned ``log lambda`` (module docstring).

    Args (beside SAC's):
        cost_limit: ``d``, the expected cost per episode allowed (``info["cost"]`` summed over an episode).
        episode_length: ``T`` of the per-step budget ``d / T``; ``None``: the env's ``spec.max_episode_steps``
            (a ``ValueError`` when it has none).
        lagrangian_lr: Adam's step on ``log lambda``.
        initial_lambda: ``lambda`` at the start (> 0: it is learned in the log).
    """

    def __init__(self, policy, env, cost_limit: float = 25.0, episode_length: int | None = None,
                 lagrangian_lr: float = 1e-3, initial_lambda: float = 1.0, _init_setup_model: bool = True,
                 **kwargs: Any):
        for name, value, low in (("cost_limit", cost_limit, 0.0), ("lagrangian_lr", lagrangian_lr, 0.0)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= low):
                raise ValueError(f"SACLagrangian: {name} must be a finite number >= 0, got {value!r}")
        if not (isinstance(initial_lambda, (int, float)) and math.isfinite(initial_lambda) and initial_lambda > 0):
            raise ValueError(f"SACLagrangian: initial_lambda must be a finite number > 0 (it is learned in the log), "
                             f"got {initial_lambda!r}")
        if "replay_buffer_class" in kwargs:
            raise ValueError("SACLagrangian: replay_buffer_class is its own CostReplayBuffer (the costs live there)")
        self.cost_limit = float(cost_limit)
        self.lagrangian_lr = float(lagrangian_lr)
        self.initial_lambda = float(initial_lambda)
        self._requested_length = episode_length
        self._running_costs: np.ndarray | None = None
        self._ended_costs: list = []
        super().__init__(policy, env, replay_buffer_class=CostReplayBuffer, _init_setup_model=_init_setup_model,
                         **kwargs)

    @property
    def lagrange_multiplier(self) -> float:
        """The current ``lambda``."""
        return float(self.log_lambda.exp().item())

    def _setup_model(self) -> None:
        super()._setup_model()
        # a loaded model has its episode_length already (SB3 loads the attributes before this), and maybe no env
        length = self._requested_length or getattr(self, "episode_length", None)
        if length is None:
            spec = self.env.get_attr("spec")[0] if self.env is not None else None
            length = getattr(spec, "max_episode_steps", None)
        if not (isinstance(length, int) and not isinstance(length, bool) and length > 0):
            raise ValueError(f"SACLagrangian: episode_length must be a positive int (the env's spec gives "
                             f"{length!r}); pass episode_length=T for the per-step budget cost_limit / T")
        self.episode_length = length
        self.per_step_budget = self.cost_limit / length
        self.cost_critic = self.policy.make_critic(features_extractor=None)
        self.cost_critic_target = self.policy.make_critic(features_extractor=None)
        self.cost_critic_target.load_state_dict(self.cost_critic.state_dict())
        self.cost_critic_target.set_training_mode(False)
        self.cost_critic.optimizer = self.policy.optimizer_class(self.cost_critic.parameters(), lr=self.lr_schedule(1),
                                                                 **self.policy.optimizer_kwargs)
        self.log_lambda = th.log(th.ones(1, device=self.device) * self.initial_lambda).requires_grad_(True)
        self.lambda_optimizer = th.optim.Adam([self.log_lambda], lr=self.lagrangian_lr)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return ([*state_dicts, "cost_critic", "cost_critic_target", "cost_critic.optimizer", "lambda_optimizer"],
                [*variables, "log_lambda"])

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_running_costs", "_ended_costs"]

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        if self._running_costs is None or len(self._running_costs) != len(dones):
            self._running_costs = np.zeros(len(dones))
        self._running_costs += [float(info.get("cost", 0.0)) for info in infos]
        for index in np.flatnonzero(dones):
            self._ended_costs.append(float(self._running_costs[index]))
            self._running_costs[index] = 0.0
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self.cost_critic.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.cost_critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        losses: dict[str, list[float]] = {"actor": [], "critic": [], "cost_critic": [], "ent_coef": []}
        for gradient_step in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = data.discounts if data.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            ent_coef = self._entropy_step(log_prob, losses)
            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
                next_q = th.min(th.cat(self.critic_target(data.next_observations, next_actions), dim=1), dim=1,
                                keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * discounts * next_q
                next_cost = th.max(th.cat(self.cost_critic_target(data.next_observations, next_actions), dim=1),
                                   dim=1, keepdim=True)[0]
                target_cost = data.costs - self.per_step_budget + (1 - data.dones) * discounts * next_cost
            losses["critic"].append(self._regress(self.critic, data, target_q))
            losses["cost_critic"].append(self._regress(self.cost_critic, data, target_cost))

            lam = self.log_lambda.exp().detach()
            reward_pi = th.min(th.cat(self.critic(data.observations, actions_pi), dim=1), dim=1, keepdim=True)[0]
            cost_pi = th.max(th.cat(self.cost_critic(data.observations, actions_pi), dim=1), dim=1, keepdim=True)[0]
            actor_loss = (ent_coef * log_prob - reward_pi + lam * cost_pi).mean()
            losses["actor"].append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            lambda_loss = -(self.log_lambda.exp() * cost_pi.detach().mean())
            self.lambda_optimizer.zero_grad()
            lambda_loss.backward()
            self.lambda_optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
                polyak_update(self.cost_critic.parameters(), self.cost_critic_target.parameters(), self.tau)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in losses.items():
            if values:
                self.logger.record(f"train/{name}_loss", float(np.mean(values)))
        self.logger.record("lagrangian/cost_value_loss", float(np.mean(losses["cost_critic"])))
        self.logger.record("lagrangian/lambda", self.lagrange_multiplier)
        if self._ended_costs:
            self.logger.record("lagrangian/episode_cost", float(np.mean(self._ended_costs)))
            self._ended_costs = []

    def _entropy_step(self, log_prob: th.Tensor, losses: dict[str, list[float]]) -> th.Tensor:
        """SAC's entropy coefficient for this gradient step, updated first when it is learned (as SB3 does)."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return self.ent_coef_tensor
        ent_coef = th.exp(self.log_ent_coef.detach())
        loss = -(self.log_ent_coef * (log_prob + float(self.target_entropy)).detach()).mean()
        losses["ent_coef"].append(loss.item())
        self.ent_coef_optimizer.zero_grad()
        loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef

    @staticmethod
    def _regress(critic, data: CostReplayBufferSamples, target: th.Tensor) -> float:
        """One step of a critic pair on its TD target; the loss."""
        loss = 0.5 * th.stack([functional.mse_loss(q, target) for q in critic(data.observations, data.actions)]).sum()
        critic.optimizer.zero_grad()
        loss.backward()
        critic.optimizer.step()
        return float(loss.item())
