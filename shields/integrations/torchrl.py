"""The envs' safety infos and the shield's report in torchrl's tensordicts (the ``torchrl`` extra).

torchrl's ``GymWrapper`` drops the step's ``info`` unless an info reader is registered, and its
``default_info_dict_reader`` cannot read ours (a ``bool`` has no ``dtype``; ``info["shield"]`` is a dict). A
torchrl user would then see no violation and no shield report. :class:`ShieldInfoReader` writes them, with specs
declared up front (no probing rollout), from a single env or a ``gymnasium.vector`` env, shielded or bare:

==============================  ==========  ===============================================================
key                             dtype       what it is
==============================  ==========  ===============================================================
``violation``                   bool        ``info["violation"]``: a barrier is negative after the step
``cost``                        float64     ``info["cost"]``: the step's safety cost
``diverged``                    bool        ``info["diverged"]``: the state left the simulated range
``h_min``                       float64     the smallest barrier value ``min_i h_i`` (``inf`` without barriers)
``h``                           float64     every barrier value, padded with ``inf`` to ``h_size`` (only with
                                            ``h_size``: the barrier count may vary, e.g. on the highway)
``env_reward``                  float64     the env's own reward (the shield's reward may subtract a penalty)
``executed_action``             float32     the action sent to the env, in the agent's units
``("shield", "reported")``      bool        the step carries a shield report (``False`` at a reset step and
                                            on a bare env; the other ``shield`` entries are then zeros)
``("shield", k)``               by key      each scalar entry ``k`` of :data:`REPORTED`, and the actions
                                            ``u_nominal`` and ``u_safe``
==============================  ==========  ===============================================================

The report's ``solver`` (a string) is left out: a tensordict entry is a tensor. A vector env's entries are read under
their ``_key`` masks. torchrl takes a vector env in the ``DISABLED`` autoreset mode (it then resets the ended
sub-envs itself, ``reset(options={"reset_mask": ...})``, which :class:`~shields.VectorCBFShield` honours);
under ``SAME_STEP`` torchrl's own terminal-observation reader fails on any info entry that is a dict absent at the
reset (``'Tensor' object has no attribute 'batch_size'``, also for a ``SyncVectorEnv`` of
:class:`~shields.CBFShield`), so :func:`torchrl_env` refuses it.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import CBFShield
    >>> env = torchrl_env(CBFShield(gym.make("LinearExploration-v0")))
    >>> rollout = env.rollout(5)
    >>> bool(rollout["next", "shield", "reported"].all()), rollout["next", "violation"].shape
    (True, torch.Size([5]))
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import BaseInfoDictReader

__all__ = ["REPORTED", "ShieldInfoReader", "torchrl_env"]

REPORTED: dict[str, torch.dtype] = {
    "intervened": torch.bool, "correction": torch.float64, "feasible": torch.bool, "certified": torch.bool,
    "min_residual": torch.float64, "solve_time_s": torch.float64, "interventions": torch.int64,
    "infeasible_steps": torch.int64, "model_residual": torch.float64, "model_mismatch": torch.bool,
    "model_mismatches": torch.int64,
}
"""The report's scalar entries the reader writes under ``"shield"``, with their dtypes."""

_ENV_KEYS: dict[str, torch.dtype] = {"violation": torch.bool, "cost": torch.float64, "diverged": torch.bool,
                                     "env_reward": torch.float64}


def _spec(shape: tuple[int, ...], dtype: torch.dtype) -> TensorSpec:
    if dtype == torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool)
    return Unbounded(shape=shape, dtype=dtype)


class ShieldInfoReader(BaseInfoDictReader):
    """torchrl info reader of the safety infos and the shield report (the keys of the module's table).

    Args:
        env: the gymnasium env (or vector env) the ``GymWrapper`` wraps: its action space and, for a vector env,
            its ``num_envs`` give the shapes.
        h_size: also write every barrier value as ``h``, padded with ``inf`` to this many; a step with more
            barriers is a ``ValueError``. ``None`` writes ``h_min`` only.
    """

    def __init__(self, env: gym.Env | gym.vector.VectorEnv, h_size: int | None = None):
        if h_size is not None and (isinstance(h_size, bool) or not isinstance(h_size, int) or h_size < 1):
            raise ValueError(f"ShieldInfoReader: h_size must be a positive int or None, got {h_size!r}")
        if isinstance(env, gym.vector.VectorEnv):
            self.batch: tuple[int, ...] = (env.num_envs,)
            space = env.single_action_space
        elif isinstance(env, gym.Env):
            self.batch = ()
            space = env.action_space
        else:
            raise TypeError(f"ShieldInfoReader: needs a gymnasium Env or VectorEnv, got {type(env).__name__}")
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"ShieldInfoReader: needs a Box action space, got {space}")
        self.action_shape = tuple(space.shape)
        self.h_size = h_size
        batch = self.batch
        entries: dict[Any, TensorSpec] = {key: _spec(batch, dtype) for key, dtype in _ENV_KEYS.items()}
        entries["h_min"] = _spec(batch, torch.float64)
        if h_size is not None:
            entries["h"] = _spec((*batch, h_size), torch.float64)
        entries["executed_action"] = _spec((*batch, *self.action_shape), torch.float32)
        report: dict[str, TensorSpec] = {"reported": _spec(batch, torch.bool)}
        report.update({key: _spec(batch, dtype) for key, dtype in REPORTED.items()})
        for key in ("u_nominal", "u_safe"):
            report[key] = _spec((*batch, *self.action_shape), torch.float32)
        entries["shield"] = Composite(report, shape=batch)
        self._info_spec = Composite(entries, shape=batch)

    @property
    def info_spec(self) -> Composite:
        return self._info_spec

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        infos = self._per_env(info_dict)
        columns: dict[Any, list[Any]] = {}
        for info in infos:
            for key, value in self._row(info).items():
                columns.setdefault(key, []).append(value)
        for key, values in columns.items():
            leaf = self._info_spec[key]
            value = torch.as_tensor(np.asarray(values if self.batch else values[0]), dtype=leaf.dtype)
            tensordict.set(key, value.reshape(leaf.shape))
        return tensordict

    def _per_env(self, info: Mapping[str, Any]) -> list[dict[str, Any]]:
        """One plain info per sub-env: a vector env's entries under their ``_key`` masks."""
        if not self.batch:
            return [dict(info)]
        count = self.batch[0]
        rows: list[dict[str, Any]] = [{} for _ in range(count)]
        for key, values in info.items():
            if key.startswith("_"):
                continue
            mask = np.asarray(info.get(f"_{key}", np.ones(count, dtype=bool)), dtype=bool)
            for e in np.flatnonzero(mask):
                rows[e][key] = ({name: column[e] for name, column in values.items() if not name.startswith("_")}
                                if isinstance(values, Mapping) else values[e])
        return rows

    def _row(self, info: Mapping[str, Any]) -> dict[Any, Any]:
        """The reader's values of one (per-env) info, defaults where an entry is absent."""
        row: dict[Any, Any] = {key: info.get(key, 0) for key in _ENV_KEYS}
        h = np.asarray(info.get("h", ()), dtype=np.float64).ravel()
        row["h_min"] = float(h.min()) if h.size else np.inf
        if self.h_size is not None:
            if h.size > self.h_size:
                raise ValueError(f"ShieldInfoReader: the step has {h.size} barriers, more than h_size={self.h_size}")
            row["h"] = np.concatenate([h, np.full(self.h_size - h.size, np.inf)])
        action = info.get("executed_action")
        row["executed_action"] = (np.zeros(self.action_shape) if action is None
                                  else np.asarray(action, dtype=np.float64).reshape(self.action_shape))
        report = info.get("shield")
        row["shield", "reported"] = isinstance(report, Mapping)
        report = report if isinstance(report, Mapping) else {}
        for key in REPORTED:
            value = report.get(key, 0)
            row["shield", key] = 0 if value is None else value
        for key in ("u_nominal", "u_safe"):
            value = report.get(key)
            row["shield", key] = (np.zeros(self.action_shape) if value is None
                                  else np.asarray(value, dtype=np.float64).reshape(self.action_shape))
        return row


def torchrl_env(env: gym.Env | gym.vector.VectorEnv, h_size: int | None = None, **kwargs: Any) -> GymWrapper:
    """``GymWrapper(env, **kwargs)`` with a :class:`ShieldInfoReader` registered (``h_size`` as there); a vector env
    must be in the ``DISABLED`` autoreset mode (``ValueError`` otherwise)."""
    if isinstance(env, gym.vector.VectorEnv):
        mode = env.metadata.get("autoreset_mode", getattr(env, "autoreset_mode", None))
        if mode != gym.vector.AutoresetMode.DISABLED:
            raise ValueError(f"torchrl_env: a vector env must be made with autoreset_mode=AutoresetMode.DISABLED "
                             f"(torchrl resets ended sub-envs itself; its reader of {mode} autoresets cannot read "
                             f"the shield's info), got {mode}")
    wrapped = GymWrapper(env, **kwargs)
    wrapped.set_info_dict_reader(ShieldInfoReader(env, h_size))
    return wrapped
