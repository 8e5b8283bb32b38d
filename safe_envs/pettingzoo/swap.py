"""``MultiRobotSwapParallelEnv``: ``MultiRobotSwap-v0`` (§5.4) as a PettingZoo ``ParallelEnv``, one agent per robot.

The robots ``robot_0 .. robot_{N-1}`` (numbered clockwise from the top, as the Gymnasium env numbers them)
act at once. The env steps one joint Gymnasium env, ``self.joint`` (``gym.make("MultiRobotSwap-v0",
**kwargs)``): the physics, the measurements (5.14), the barriers (5.7) and the time limit are that env's,
so the two versions agree step for step (tested).

Per agent ``i`` (float32):

* **observation**, shape ``(2N + 3,)``: its own position ``p_i`` (2, m); its own measurements of
  ``p_i - p_j`` (5.14) for every other robot ``j`` in increasing ``j`` (``2(N - 1)``, m); its measurement
  confidence ``1/phi_i`` (1, 1/m); its goal (2, m). No robot sees another's true position.
* **action**: its velocity ``u_i`` (2, m/s) in ``[-u_max, u_max]``.
* **reward**: its own share ``-int (Q ||p_i - goal_i||^2 + R ||u_i||^2) dt`` of the joint cost (the
  joint env's ``info["agent_rewards"]``); the shares sum to the joint reward.
* **info**: ``h`` (its ``N - 1`` pairwise barriers ``||p_i - p_j|| - D_s``, true, m), ``violation``,
  ``cost`` (1.0 when one of its pairs is violated), ``t`` (s).

The robots end together: a violation under ``terminate_on_violation=True`` terminates every agent, and the
time limit (400 steps) truncates every agent. ``state()`` is the true joint position ``(2N,)``, for
centralized critics.

Shields go on :attr:`joint` through :meth:`wrap_joint`, so the action they certify is the joint action
the physics executes, whatever PettingZoo wrappers sit above (:mod:`shields.integrations.pettingzoo`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

import safe_envs  # noqa: F401  (registers MultiRobotSwap-v0)
from safe_envs.multi_robot_swap import MultiRobotSwapEnv

__all__ = ["MultiRobotSwapParallelEnv"]


class MultiRobotSwapParallelEnv(ParallelEnv):
    """One PettingZoo agent per robot of ``MultiRobotSwap-v0`` (see module docstring).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (the joint env's picture).
        **kwargs: ``MultiRobotSwap-v0``'s (``n_agents``, ``measurement_errors``, ``error_direction``, ``dt``,
            ``terminate_on_violation``, ..., and ``gym.make``'s ``max_episode_steps``).
    """

    metadata = {"name": "multi_robot_swap_v0", "render_modes": ["rgb_array"], "render_fps": 20,
                "is_parallelizable": True}

    def __init__(self, render_mode: str | None = None, **kwargs: Any):
        self.joint: gym.Env = gym.make("MultiRobotSwap-v0", render_mode=render_mode, **kwargs)
        swap = self.joint.unwrapped
        if not isinstance(swap, MultiRobotSwapEnv):  # pragma: no cover - the registry's entry point
            raise TypeError(f"MultiRobotSwapParallelEnv: MultiRobotSwap-v0 made a {type(swap).__name__}")
        self.render_mode = render_mode
        self.n = n = swap.params.n_agents
        self.goals = swap.goals.astype(np.float32)
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        u_max = swap.params.u_max
        self.observation_spaces = {a: gym.spaces.Box(-np.inf, np.inf, shape=(2 * n + 3,), dtype=np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: gym.spaces.Box(-u_max, u_max, shape=(2,), dtype=np.float32)
                              for a in self.possible_agents}
        self.state_space = gym.spaces.Box(-np.inf, np.inf, shape=(2 * n,), dtype=np.float32)
        # robot i's pairs among the joint env's barriers (i < j order), and its "others" in increasing order
        self._pairs_of = [np.array([k for k, pair in enumerate(swap.pairs) if i in pair]) for i in range(n)]
        self._others = [np.array([j for j in range(n) if j != i]) for i in range(n)]
        self._positions = np.zeros((n, 2))
        self.joint_info: dict = {}
        """The joint env's ``info`` of the last ``reset`` or ``step`` (``info["shield"]`` when shielded)."""

    # ----------------------------------------------------------------- PettingZoo API
    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Reset the joint env and bring every robot back.

        ``options["state"]`` goes to the joint env; other keys are ignored with a warning (PettingZoo's API
        test passes made-up options, which the joint env would refuse).
        """
        options = dict(options or {})
        unknown = sorted(set(options) - {"state"})
        if unknown:
            warnings.warn(f"MultiRobotSwapParallelEnv.reset: ignoring unknown options {unknown}", stacklevel=2)
        _, info = self.joint.reset(seed=seed, options={k: options[k] for k in options if k == "state"} or None)
        self.joint_info = info
        self.agents = self.possible_agents[:]
        return self._observations(info), self._infos(info)

    def step(self, actions: dict):
        """Step every robot at once; ``actions`` maps each live agent to its ``(2,)`` velocity (m/s)."""
        if not self.agents:
            raise RuntimeError("MultiRobotSwapParallelEnv.step: no live agents; call reset()")
        missing, unknown = set(self.agents) - set(actions), set(actions) - set(self.agents)
        if missing or unknown:
            raise ValueError(f"MultiRobotSwapParallelEnv.step: actions must name every live agent once; missing "
                             f"{sorted(missing)}, unknown {sorted(unknown)}")
        joint_action = np.empty(2 * self.n, dtype=np.float32)
        for agent, action in actions.items():
            value = np.asarray(action, dtype=np.float32)
            if value.size != 2:
                raise ValueError(f"MultiRobotSwapParallelEnv.step: {agent}'s action must have 2 entries (a "
                                 f"velocity in m/s), got shape {value.shape}")
            i = self._index[agent]
            joint_action[2 * i: 2 * i + 2] = value.reshape(2)
        _, _, terminated, truncated, info = self.joint.step(joint_action)
        self.joint_info = info
        observations, infos = self._observations(info), self._infos(info)
        shares = np.asarray(info["agent_rewards"], dtype=np.float64)
        rewards = {agent: float(shares[self._index[agent]]) for agent in self.agents}
        terminations = dict.fromkeys(self.agents, bool(terminated))
        truncations = dict.fromkeys(self.agents, bool(truncated))
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The true joint position ``(2N,)`` (m)."""
        return self._positions.reshape(-1).astype(np.float32)

    def render(self):
        return self.joint.render()

    def close(self) -> None:
        self.joint.close()

    # ----------------------------------------------------------------- the joint env
    def wrap_joint(self, wrapper: Callable[[gym.Env], gym.Env]) -> gym.Env:
        """Put a Gymnasium wrapper on the joint env the robots step through, and return it.

        Call it before ``reset``; the shields of :mod:`shields.integrations.pettingzoo` use it.
        """
        self.joint = wrapper(self.joint)
        return self.joint

    def agent_index(self, agent: str) -> int:
        """The robot number ``i`` of ``agent`` (its slice of the joint action is ``[2i, 2i + 2)``)."""
        if agent not in self._index:
            raise KeyError(f"MultiRobotSwapParallelEnv: unknown agent {agent!r}; agents: {self.possible_agents}")
        return self._index[agent]

    def _observations(self, info: dict) -> dict:
        self._positions = np.asarray(info["positions"], dtype=np.float64)
        measured = np.asarray(info["relative_measurements"])
        confidence = np.asarray(info["confidence"])
        return {agent: np.concatenate([self._positions[i], measured[i, self._others[i]].reshape(-1),
                                       confidence[i:i + 1], self.goals[i]]).astype(np.float32)
                for agent, i in ((a, self._index[a]) for a in self.agents)}

    def _infos(self, info: dict) -> dict:
        h = np.asarray(info["h"], dtype=np.float64)
        infos = {}
        for agent in self.agents:
            own = h[self._pairs_of[self._index[agent]]]
            violation = bool(np.any(own < 0.0))
            infos[agent] = {"h": own, "violation": violation, "cost": 1.0 if violation else 0.0, "t": info["t"]}
        return infos
