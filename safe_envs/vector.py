"""Native vector envs: every sub-env stepped in one numpy pass (``gym.make_vec(..., "vector_entry_point")``).

:class:`LinearExplorationVectorEnv`, :class:`LaneKeepingVectorEnv`, :class:`UrbanCrossingVectorEnv` and
:class:`MultiRobotSwapVectorEnv` (all on :class:`LinearVectorEnv`) are the ``vector_entry_point`` of
``LinearExploration-v0``, ``LaneKeeping-v0``, ``UrbanCrossing-v0`` and ``MultiRobotSwap-v0``:

    >>> import gymnasium as gym, safe_envs
    >>> envs = gym.make_vec("LinearExploration-v0", num_envs=4, vectorization_mode="vector_entry_point")
    >>> obs, infos = envs.reset(seed=0)
    >>> obs.shape, infos["h"].shape
    ((4, 2), (4, 4))

**Per sub-env it is the single env.** Sub-env ``i`` reset with ``seed + i`` (gymnasium's convention) draws its
start from its own generator, as ``gym.make(id).reset(seed=seed + i)`` does, and steps bit for bit as that env
does under the same actions: the states, rewards, terminations (a violation, where the env ends on one),
truncations (the time limit, the divergence bound) and ``info["h"]``, ``"cost"``, ``"violation"``, ``"t"``,
``"diverged"`` (and the lane's ``"disturbance"``) (tested).
That needs the same floating-point operations: numpy's stacked ``matmul`` of ``(E, n, 1)`` vectors computes each
product as the single env's ``A @ x`` does, where ``X @ A.T`` (one BLAS call) rounds differently in the last
bit (measured: 673 of 1024 rows for ``n = 2``).

**Autoreset**: gymnasium's three modes (``autoreset_mode``), as ``SyncVectorEnv`` implements them. ``NEXT_STEP``
(default): the step after an episode ends resets that sub-env (reward 0, not done). ``SAME_STEP``: the step
that ends it resets it at once, with ``infos["final_obs"]`` and ``infos["final_info"]``. ``DISABLED``: the
caller resets with ``reset(options={"reset_mask": mask})``. ``infos`` holds one array per key over the sub-envs,
each with its ``"_key"`` mask, as gymnasium's vector envs give them.

**For shields**: ``barrier_offsets`` (``(E, 2n)``) and ``barrier_normals`` (``(2n, n)``) are the affine barriers as
arrays, ``states`` the true states ``(E, n)``; the contract's ``model`` and ``barriers`` are the single env's. The
urban crossing's barriers move and come and go: ``barrier_groups()`` gives them by layout instead.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from safe_envs.base import row_dots, uniform_box
from safe_envs.lane_keeping import LaneKeepingEnv
from safe_envs.linear_exploration import LinearExplorationEnv
from safe_envs.multi_robot_swap import MultiRobotSwapEnv
from safe_envs.spec import AffineBarrier, RelativeMeasurements, SafetySpec
from safe_envs.urban_crossing import (
    CROSSING_HEADWAY,
    HEADWAY_GRADIENT,
    LEAD_HEADWAY,
    UrbanCrossingEnv,
    initial_scene,
    lead_after,
    scene_observations,
    vehicle_2_guarded,
    vehicle_2_in_lane,
    vehicle_2_visible,
)
from safe_envs.validation import ActionCheck, clip_into

__all__ = ["LaneKeepingVectorEnv", "LinearExplorationVectorEnv", "LinearVectorEnv", "MultiRobotSwapVectorEnv",
           "UrbanCrossingVectorEnv"]

INFO_KEYS = ("h", "cost", "violation", "t", "diverged")


def _stacked(matrix: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``matrix @ row`` for every row of ``rows`` ``(E, k)``, rounded as a single ``matrix @ row`` is."""
    return np.matmul(matrix, rows[..., None])[..., 0]


class LinearVectorEnv(VectorEnv):
    """``num_envs`` copies of a linear env with static affine barriers in one numpy pass (module docstring).

    A subclass names the single env (``single_class``) and fills in the hooks: ``_start`` (one sub-env's start,
    drawn from its generator as the single env draws it), ``_disturbances`` (``(E, p)`` at the sub-envs' times,
    or ``None``), ``_observations``, ``_diverged`` and ``_extra_infos``.

    Args:
        num_envs: sub-envs, >= 1.
        max_episode_steps: the time limit of each sub-env (the registered one by default).
        autoreset_mode: a ``gymnasium.vector.AutoresetMode`` or its value.
        render_mode: not supported (``None``); render the single env.
        **kwargs: the single env's keyword arguments.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    single_class: Any = None
    extra_keys: tuple = ()
    shared_attributes: tuple = ("model", "barriers", "dt", "render_mode")
    """What ``get_attr`` reads from the single env, the same for every sub-env (parameters, not state)."""

    def __init__(self, num_envs: int, max_episode_steps: int | None = 200,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, render_mode: str | None = None,
                 **kwargs: Any):
        owner = type(self).__name__
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"{owner}: num_envs must be an int >= 1, got {num_envs!r}")
        if max_episode_steps is not None and not (isinstance(max_episode_steps, int) and max_episode_steps >= 1):
            raise ValueError(f"{owner}: max_episode_steps must be an int >= 1 or None, got {max_episode_steps!r}")
        if render_mode is not None:
            raise ValueError(f"{owner}: render_mode is not supported; render a single env")
        self.single = self.single_class(**kwargs)  # the template: parameters, model, cost, barriers
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode = None
        self.single_observation_space = self.single.observation_space
        self.single_action_space = self.single.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.action_check = ActionCheck(owner, cast(Any, self.single_action_space))  # a Box (the single env's)
        model = self.single.model
        self.model, self.dt = model, self.single.dt
        self._barriers: tuple | None = getattr(self.single, "barriers", None)  # None: they move (no static set)
        static = self._barriers or ()
        affine = self._barriers is not None and all(isinstance(b, AffineBarrier) for b in static)
        self.barrier_normals = np.array([b.c for b in static]) if affine else None
        self._offsets = np.array([b.d for b in static]) if affine else None
        n = model.state_dim
        self.states = np.zeros((num_envs, n))
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._done = np.zeros(num_envs, dtype=bool)
        self._generators: list = [None] * num_envs

    # ------------------------------------------------------------------ the contract, as arrays
    @property
    def barriers(self) -> tuple:
        """The single env's static barriers; ``AttributeError`` where they move (read ``get_attr("safety")``)."""
        if self._barriers is None:
            raise AttributeError(f"{type(self).__name__}: its barriers move with the other agents (no static "
                                 "barriers); each sub-env's are in get_attr('safety')")
        return self._barriers

    @property
    def barrier_offsets(self) -> np.ndarray:
        """``(E, 2n)``: every sub-env's barrier offsets ``d`` (static: the same for all); affine barriers only."""
        if self._offsets is None:
            raise AttributeError(f"{type(self).__name__}: its barriers are not affine (no barrier offsets)")
        return np.broadcast_to(self._offsets, (self.num_envs, self._offsets.size))

    def get_attr(self, name: str) -> tuple:
        """Per sub-env, as gymnasium's vector envs give it: ``safety`` (each sub-env's
        :class:`~safe_envs.spec.SafetySpec`), or the single env's ``unwrapped`` and :attr:`shared_attributes`
        (``model``, ``barriers``, ``dt``, ``render_mode`` and the env's own parameters). So
        :class:`shields.VectorCBFShield` works on this env unchanged."""
        if name == "safety":
            return tuple(self.safety_of(i) for i in range(self.num_envs))
        if name in self.shared_attributes:
            return (getattr(self.single, name),) * self.num_envs
        if name == "unwrapped":
            return (self.single,) * self.num_envs
        known = ", ".join(("safety", "unwrapped") + self.shared_attributes)
        raise AttributeError(f"{type(self).__name__}.get_attr: no sub-env attribute {name!r} (known: {known})")

    def safety_of(self, i: int) -> SafetySpec:
        """Sub-env ``i``'s :class:`~safe_envs.spec.SafetySpec`, as the single env's ``safety`` (what
        ``get_attr("safety")`` gives for every sub-env)."""
        return SafetySpec(self.barriers, state=self.states[i].copy())

    def _values(self, states: np.ndarray) -> np.ndarray:
        """``h`` ``(E, 2n)``, each ``c . x + d`` rounded as the single env's (:func:`safe_envs.base.row_dots`)."""
        return row_dots(cast(np.ndarray, self.barrier_normals), states) + self._offsets

    # ------------------------------------------------------------------ reset
    def _reset_one(self, i: int, seed: int | None) -> None:
        if seed is not None or self._generators[i] is None:
            self._generators[i], _ = seeding.np_random(seed)
        self.states[i] = self._start(i, self._generators[i])
        self._steps[i] = 0
        self._done[i] = False

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every sub-env, or those of ``options["reset_mask"]``; ``seed`` an int (``seed + i``) or a list."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"{type(self).__name__}.reset: unknown options {sorted(options)}; known: ['reset_mask']")
        seeds = ([None] * self.num_envs if seed is None else
                 [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed))
        if len(seeds) != self.num_envs:
            raise ValueError(f"{type(self).__name__}.reset: {len(seeds)} seeds for {self.num_envs} sub-envs")
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (self.num_envs,)):
            raise ValueError(f"{type(self).__name__}.reset: options['reset_mask'] must be a bool array of shape "
                             f"({self.num_envs},), got {mask!r}")
        for i in np.flatnonzero(mask):
            self._reset_one(int(i), seeds[i])
        return self._observations(), self._infos(mask, np.zeros(self.num_envs, dtype=bool))

    # ------------------------------------------------------------------ step
    def step(self, actions):
        """One step of every sub-env (those that ended reset first, in ``NEXT_STEP`` mode)."""
        u = self.action_check.batch(actions)
        if u.shape[0] != self.num_envs:
            raise ValueError(f"{type(self).__name__}: actions must have shape ({self.num_envs}, "
                             f"{self.action_check.size}), got {np.shape(actions)}")
        resetting = self._done.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros_like(self._done)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._done.any():
            raise ValueError(f"{type(self).__name__}: sub-envs {np.flatnonzero(self._done).tolist()} ended; reset them "
                             "with reset(options={'reset_mask': mask}) (autoreset_mode is DISABLED)")
        stepping = ~resetting
        rewards = np.zeros(self.num_envs)
        rewards[stepping] = self._advance(stepping, u[stepping])
        self._steps[stepping] += 1
        h = self._values(self.states)
        not_finite = self._not_finite(h)  # a NaN or inf state: a violation, and the sub-env's episode ends
        violation = np.any(h < 0.0, axis=1) | not_finite
        diverged = self._diverged(self.states) | not_finite
        terminated = stepping & violation & self.single.terminate_on_violation
        truncated = stepping & (diverged | (self._steps >= self.max_episode_steps if self.max_episode_steps else
                                            np.zeros(self.num_envs, dtype=bool)))
        for i in np.flatnonzero(resetting):
            self._reset_one(int(i), None)
        self._done = terminated | truncated
        diverged &= stepping
        infos = self._infos(np.ones(self.num_envs, dtype=bool), diverged)
        observations = self._observations()
        if self.autoreset_mode == AutoresetMode.SAME_STEP and self._done.any():
            ended = self._done.copy()
            final_obs = np.full(self.num_envs, None, dtype=object)  # not np.array(list): that stacks equal
            for i in np.flatnonzero(ended):  # shapes into a 2-D object array when every sub-env ends at once
                final_obs[i] = observations[i]
            infos["final_obs"] = final_obs
            infos["_final_obs"] = ended
            infos["final_info"] = {**{key: value.copy() for key, value in infos.items() if not key.startswith("_")
                                      and key != "final_obs"},
                                   **{f"_{key}": ended.copy() for key in INFO_KEYS + self.extra_keys}}
            infos["_final_info"] = ended
            for i in np.flatnonzero(ended):
                self._reset_one(int(i), None)
            self._done[:] = False
            fresh = self._infos(ended, np.zeros(self.num_envs, dtype=bool))
            for key in INFO_KEYS + self.extra_keys:
                infos[key][ended] = fresh[key][ended]
            observations = self._observations()
        return observations, rewards, terminated, truncated, infos

    # ------------------------------------------------------------------ observations and infos
    def _infos(self, mask: np.ndarray, diverged: np.ndarray) -> dict:
        h = self._values(self.states)
        violation = np.any(h < 0.0, axis=1) | self._not_finite(h)
        infos = {"h": h, "cost": np.where(violation, 1.0, 0.0), "violation": violation,
                 "t": self._steps * self.dt, "diverged": diverged.copy(), **self._extra_infos(mask)}
        for key in INFO_KEYS + self.extra_keys:
            infos[f"_{key}"] = mask.copy()
        return infos

    def _not_finite(self, h: np.ndarray) -> np.ndarray:
        """The sub-envs whose state is not finite or whose barrier values are NaN (the single env's check)."""
        return ~np.isfinite(self.states).all(axis=1) | np.isnan(h).any(axis=1)  # (+inf: an absent barrier)

    # ------------------------------------------------------------------ hooks
    def _start(self, i: int, rng: np.random.Generator) -> np.ndarray:
        """Sub-env ``i``'s start state, drawn from its generator ``rng`` as the single env draws it (an env with
        more than the state, such as the urban crossing's other agents, sets theirs at ``i`` too)."""
        raise NotImplementedError

    def _advance(self, stepping: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Step the sub-envs ``stepping`` (a mask) with actions ``u``; return their rewards. The single env's
        :class:`~safe_envs.base.ZOHStep`, stacked: ``z = [x; u; d]``, the cost ``z' Wd z`` as ``(z @ Wd) @ z`` and
        ``model.step_matrix @ z``."""
        x = self.states[stepping]
        d = self._disturbances(self._steps[stepping])
        z = np.concatenate([x, u] + ([] if d is None else [d]), axis=1)
        cost = np.matmul(np.matmul(z[:, None, :], self.single._cost.Wd), z[:, :, None])[:, 0, 0]
        self.states[stepping] = _stacked(self.model.step_matrix, z)
        return -cost

    def _disturbances(self, steps: np.ndarray) -> np.ndarray | None:
        return None

    def _observations(self) -> np.ndarray:
        return self.states.astype(np.float32)

    def _diverged(self, states: np.ndarray) -> np.ndarray:
        return np.zeros(len(states), dtype=bool)

    def _extra_infos(self, mask: np.ndarray) -> dict:
        """Env-specific ``info`` arrays; what draws random numbers draws for the sub-envs of ``mask`` only."""
        return {}

    def render(self):
        return None

    def close_extras(self, **kwargs: Any) -> None:
        self.single.close()


class LinearExplorationVectorEnv(LinearVectorEnv):
    """``LinearExploration-v0``'s ``vector_entry_point`` (module docstring): starts uniform in ``init_fraction``
    of the box, observations clipped to the divergence bound, truncated beyond it."""

    single_class = LinearExplorationEnv

    def __init__(self, num_envs: int, max_episode_steps: int | None = 200, **kwargs: Any):
        super().__init__(num_envs, max_episode_steps, **kwargs)
        params = self.single.params
        self._bound = params.divergence_bound

    def _start(self, i: int, rng: np.random.Generator) -> np.ndarray:
        return uniform_box(rng, self.single._start_low, self.single._start_high)

    def _observations(self) -> np.ndarray:
        return clip_into(self.states, -self._bound, self._bound).astype(np.float32)

    def _diverged(self, states: np.ndarray) -> np.ndarray:
        return np.any(np.abs(states) > self._bound, axis=1)  # the single env's any(|x_i| > bound)


class LaneKeepingVectorEnv(LinearVectorEnv):
    """``LaneKeeping-v0``'s ``vector_entry_point``: starts uniform in ``init_y`` and ``init_rates``, the curvature
    ``d(t)`` of the schedule at each sub-env's own time (``info["disturbance"]``), a violation ends the episode by
    default (``terminate_on_violation=True``, as the single env)."""

    single_class = LaneKeepingEnv
    extra_keys = ("disturbance",)

    def _start(self, i: int, rng: np.random.Generator) -> np.ndarray:
        return uniform_box(rng, self.single._start_low, self.single._start_high)

    def _disturbance(self, steps: np.ndarray) -> np.ndarray:
        """``d`` at the sub-envs' times ``steps * dt``, as the single env reads ``disturbance_at(t)``: the level of
        the last start ``<= t + 1e-12`` (the starts increase), 0 before the first; by ``searchsorted``, the same
        floats as the single env's loop without a Python call per sub-env."""
        schedule = self.__dict__.get("_schedule")
        if schedule is None:
            table = np.asarray(self.single.params.disturbance_schedule, dtype=np.float64).reshape(-1, 2)
            schedule = self._schedule = (table[:, 0].copy(), np.concatenate([[0.0], table[:, 1]]))
        starts, levels = schedule
        return levels[np.searchsorted(starts, steps * self.dt + 1e-12, side="right")]

    def _disturbances(self, steps: np.ndarray) -> np.ndarray:
        return self._disturbance(steps)[:, None]

    def _extra_infos(self, mask: np.ndarray) -> dict:
        return {"disturbance": self._disturbance(self._steps)}


class MultiRobotSwapVectorEnv(LinearVectorEnv):
    """``MultiRobotSwap-v0``'s ``vector_entry_point``: ``N`` robots per sub-env, the state ``(E, 2N)`` positions.

    Every sub-env starts on the circle (no random start). The reward and each robot's share
    (``info["agent_rewards"]``) are the single env's quadratic forms, stacked. ``h`` is every pair's distance
    minus ``D_s``. Each sub-env's measurements (5.14) are drawn from its own generator, only when that sub-env's
    ``info`` is made, as the single env draws them. ``get_attr("safety")`` carries them (what
    :class:`~shields.InfoGapCBFShield`'s filter reads). The barriers are distances, so there are no
    ``barrier_offsets``, and :class:`~shields.VectorCBFShield` reads the specs.
    """

    single_class = MultiRobotSwapEnv
    extra_keys = ("positions", "relative_measurements", "confidence", "measurement_errors", "agent_rewards")

    def __init__(self, num_envs: int, max_episode_steps: int | None = 400, **kwargs: Any):
        super().__init__(num_envs, max_episode_steps, **kwargs)
        single = self.single
        self._agents = single.params.n_agents
        self._measured = np.zeros((num_envs, self._agents, self._agents, 2))
        self._agent_rewards = np.zeros((num_envs, self._agents))

    def _start(self, i: int, rng: np.random.Generator) -> np.ndarray:
        return self.single.start.reshape(-1).copy()

    def _reset_one(self, i: int, seed: int | None) -> None:
        super()._reset_one(i, seed)
        self._agent_rewards[i] = 0.0

    def _advance(self, stepping: np.ndarray, u: np.ndarray) -> np.ndarray:
        single, n = self.single, self._agents
        x = self.states[stepping]
        z = np.concatenate([x - single.goal, u], axis=1)  # QuadraticStepCost(x - goal, u)
        cost = np.matmul(np.matmul(z[:, None, :], single._cost.Wd), z[:, :, None])[:, 0, 0]
        shares = np.concatenate([x.reshape(-1, n, 2) - single.goals, u.reshape(-1, n, 2)], axis=2).reshape(-1, 4)
        self._agent_rewards[stepping] = -np.einsum("ni,ij,nj->n", shares, single._agent_cost.Wd,
                                                   shares).reshape(-1, n)
        self.states[stepping] = _stacked(self.model.step_matrix, np.concatenate([x, u], axis=1))  # model.step(x, u)
        return -cost

    def _values(self, states: np.ndarray) -> np.ndarray:
        positions = states.reshape(len(states), self._agents, 2)
        delta = positions[:, self.single._pair_i] - positions[:, self.single._pair_j]
        return np.linalg.norm(delta, axis=2) - self.single.params.safe_distance

    def _extra_infos(self, mask: np.ndarray) -> dict:
        params, n = self.single.params, self._agents
        positions = self.states.reshape(self.num_envs, n, 2)
        chosen = np.flatnonzero(mask)
        if len(chosen):
            true = positions[chosen, :, None, :] - positions[chosen, None, :, :]
            if params.error_direction == "harmful":
                norm = np.linalg.norm(true, axis=3, keepdims=True)
                direction = np.divide(true, norm, out=np.zeros_like(true), where=norm > 0)
            else:  # each sub-env's own generator, as the single env's np_random
                angle = np.stack([self._generators[i].uniform(0.0, 2 * np.pi, size=(n, n)) for i in chosen])
                direction = np.stack([np.cos(angle), np.sin(angle)], axis=3)
            measured = true + params.errors[None, :, None, None] * direction
            index = np.arange(n)
            measured[:, index, index] = 0.0
            self._measured[chosen] = measured
        count = self.num_envs
        return {"positions": positions.copy(), "relative_measurements": self._measured.copy(),
                "confidence": np.tile(self.single.confidence, (count, 1)),
                "measurement_errors": np.tile(params.errors, (count, 1)),
                "agent_rewards": self._agent_rewards.copy()}

    def safety_of(self, i: int) -> SafetySpec:
        return SafetySpec(self.barriers, state=self.states[i].copy(),
                          measurements=RelativeMeasurements(self._measured[i].copy(), self.single.confidence.copy()))


class UrbanCrossingVectorEnv(LinearVectorEnv):
    """``UrbanCrossing-v0``'s ``vector_entry_point``: every sub-env's ego, vehicles 1 and 2 and the lead agent in
    one numpy pass (the lead agent's (4.41) RK4 of scenario 3 too), ``info["h"] = [l_2, l_3]`` and the single
    env's ``vehicle_2_visible``, ``vehicle_2_in_lane`` and ``agent_states``.

    The barriers move with the other agents, so there are no static ``barriers`` and no ``barrier_offsets``;
    :meth:`barrier_groups` gives them as arrays, by layout (what the batched shields read). ``get_attr("safety")``
    (and :meth:`safety_of`) gives each sub-env's spec as the single env builds it (the oracle's barriers with
    ``d_next`` and the sensed ``agents``): it loads the sub-env's scene into the template env ``single`` and reads
    its ``safety``, so after that call the template holds the last sub-env's scene.
    """

    single_class = UrbanCrossingEnv
    extra_keys = ("vehicle_2_visible", "vehicle_2_in_lane", "agent_states")
    shared_attributes = LinearVectorEnv.shared_attributes + ("barrier_motion", "operating_box", "x_min", "cost",
                                                             "params")

    def __init__(self, num_envs: int, max_episode_steps: int | None = 400, **kwargs: Any):
        super().__init__(num_envs, max_episode_steps, **kwargs)
        self.params = p = self.single.params
        self._y1, self._x2, self._y3 = np.zeros(num_envs), np.zeros(num_envs), np.zeros(num_envs)
        self._lead_cache: tuple | None = None  # (steps, y3, the lead agents one step ahead)
        crossing = AffineBarrier(CROSSING_HEADWAY, c=HEADWAY_GRADIENT, d=p.y_cross, alpha=p.alpha)
        lead = AffineBarrier(LEAD_HEADWAY, c=HEADWAY_GRADIENT, d=0.0, d_next=0.0, alpha=p.alpha)  # offsets: arrays
        self._layouts = ((lead,), (crossing, lead))

    def _start(self, i: int, rng: np.random.Generator) -> np.ndarray:
        x, self._y1[i], self._x2[i], self._y3[i] = initial_scene(self.params, rng)
        return x

    def _advance(self, stepping: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The single env's order: the reward on the ego's state, then the agents, then the ego."""
        p, dt = self.params, self.dt
        self._y3[stepping] = self._lead_next()[stepping]
        self._x2[stepping] += p.v2 * dt
        self._y1[stepping] += p.v1 * dt
        return super()._advance(stepping, u)

    def _values(self, states: np.ndarray) -> np.ndarray:
        """``[l_2, l_3]`` per sub-env (4.39), ``l_2 = +inf`` while vehicle 2 is not in the ego's lane before it."""
        ego = row_dots(HEADWAY_GRADIENT[None], states)[:, 0]
        applies = vehicle_2_in_lane(self.params, self._x2) & (states[:, 0] <= self.params.y_cross)
        l2 = np.where(applies, self.params.y_cross + ego, np.inf)
        return np.stack([l2, self._y3 + ego], axis=1)

    def _observations(self) -> np.ndarray:
        return scene_observations(self.params, self._steps * self.dt, self.states, self._y1, self._x2, self._y3)

    def _extra_infos(self, mask: np.ndarray) -> dict:
        count, p = self.num_envs, self.params
        agents = np.stack([np.stack([np.full(count, p.lane_width), self._y1], axis=1),
                           np.stack([self._x2, np.full(count, p.y_cross)], axis=1),
                           np.stack([np.zeros(count), self._y3], axis=1)], axis=1)
        return {"vehicle_2_visible": vehicle_2_visible(p, self._x2),
                "vehicle_2_in_lane": vehicle_2_in_lane(p, self._x2), "agent_states": agents}

    def _lead_next(self) -> np.ndarray:
        """Every sub-env's lead agent one step ahead (:func:`~safe_envs.urban_crossing.lead_after`), computed once
        per state: the shield's ``d_next`` and the step share it (scenario 3's RK4 is most of a step)."""
        cached = self._lead_cache
        if cached is None or not (np.array_equal(cached[0], self._steps) and np.array_equal(cached[1], self._y3)):
            cached = self._lead_cache = (self._steps.copy(), self._y3.copy(),
                                         lead_after(self.params, self._steps * self.dt, self._y3, self.dt))
        return cached[2]

    def barrier_groups(self) -> list:
        """The sub-envs' barriers as arrays: ``[(barriers, indices, d, d_next)]``, one entry per layout in use.

        The sub-envs ``indices`` list the barriers ``barriers`` (names, normals and gains as the single env's
        spec; their offsets are placeholders), with offsets ``d`` and ``d_next`` ``(len(indices), nb)``: vehicle
        2's (static, ``y_cross``) where it is listed, and the lead agent's now and one step ahead (from its law,
        as the single env's ``d_next``, bit for bit).
        """
        p = self.params
        guarded = vehicle_2_guarded(p, self._x2, self.states[:, 0])
        lead, lead_next = self._y3, self._lead_next()
        groups = []
        for barriers, members in zip(self._layouts, (np.flatnonzero(~guarded), np.flatnonzero(guarded))):
            if len(members):
                crossing = [np.full(len(members), p.y_cross)] if len(barriers) == 2 else []
                groups.append((barriers, members, np.stack(crossing + [lead[members]], axis=1),
                               np.stack(crossing + [lead_next[members]], axis=1)))
        return groups

    def safety_of(self, i: int) -> SafetySpec:
        single = self.single
        single._x, single._y1, single._x2, single._y3 = (self.states[i].copy(), float(self._y1[i]),
                                                        float(self._x2[i]), float(self._y3[i]))
        single._t, single._steps, single._has_reset = float(self._steps[i] * self.dt), int(self._steps[i]), True
        return single.safety
