"""The batched CBF shield on torch tensors, for training loops whose states and actions live on a GPU.

:class:`TorchCBFFilter` certifies a batch of actions for a batch of states of one known linear model with one
input and static (or per-sub-env) affine barriers, without leaving the device:
:class:`~shields.core.batch_kernels.TorchIntervalKernel` computes every sub-env's interval, clips, rounds to the
action dtype and verifies the executed action, all in float64 on ``device``. The sub-envs it cannot certify
in closed form (an empty interval: the rows conflict) are copied to the CPU and go through the per-env
:class:`~shields.filters.cbf.CBFFilter` (DAQP, the slack QP, the backup action), as in :class:`~shields.BatchCBFFilter`;
nothing passes unverified and ``report["feasible"]`` says where the slack QP answered.

Example (CPU torch; pass ``device="cuda"`` on a GPU):
    >>> import gymnasium as gym, torch, safe_envs
    >>> shield = TorchCBFFilter.from_env(gym.make("LaneKeeping-v0"), device="cpu")
    >>> states = torch.zeros(4, 4, dtype=torch.float64)
    >>> u_safe, report = shield.certify(states, torch.full((4, 1), 0.1))
    >>> u_safe.shape, report["feasible"].tolist()
    (torch.Size([4, 1]), [True, True, True, True])
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import gymnasium as gym
import numpy as np

from safe_envs.spec import LinearModel, SafetySpec, read_contract
from shields.core.batch_kernels import PENDING, TorchIntervalKernel
from shields.filters.cbf import CBFFilter

__all__ = ["TorchCBFFilter"]


class TorchCBFFilter:
    """CBF-QP certification of ``(E, m=1)`` torch actions at ``(E, n)`` torch states (module docstring).

    Args:
        model: the plant (:class:`~safe_envs.spec.LinearModel` with one input).
        low, high: the action bounds.
        barriers: the static affine barriers (:class:`~safe_envs.spec.AffineBarrier`); :meth:`certify` may give
            each sub-env its own offsets.
        alpha: class-K gains, as for :class:`~shields.CBFShield`.
        device: a torch device (``"cpu"``, ``"cuda"``, ...).
        action_dtype: the dtype the action is executed in (rounded to, then verified).
    """

    def __init__(self, model: LinearModel, low, high, barriers, alpha=None, device: Any = "cpu",
                 action_dtype: Any = np.float32):
        import torch

        if not isinstance(model, LinearModel):
            raise TypeError(f"TorchCBFFilter needs a safe_envs.spec.LinearModel, got {type(model).__name__}")
        if model.action_dim != 1:
            raise ValueError(f"TorchCBFFilter: one input only (the interval kernel), the model has {model.action_dim}"
                             "; use shields.BatchCBFFilter on numpy arrays")
        self.torch = torch
        self.device = torch.device(device)
        low = np.asarray(low, dtype=np.float64).reshape(-1)
        high = np.asarray(high, dtype=np.float64).reshape(-1)
        self.filter = CBFFilter(model, low, high, alpha=alpha, action_dtype=action_dtype)
        self.barriers = tuple(barriers)
        moving = [b.name for b in self.barriers if getattr(b, "d_next", None) is not None]
        if moving:
            raise ValueError(f"TorchCBFFilter: static barriers only; {moving} move (d_next); use shields.CBFShield")
        stack = self.filter.stacked(self.barriers)
        if stack is None:
            raise TypeError("TorchCBFFilter needs affine barriers (safe_envs.spec.AffineBarrier); got "
                            f"{[type(b).__name__ for b in self.barriers]}")
        self.stack = stack
        self.kernel = TorchIntervalKernel(stack, low[0], high[0], self.filter._ulp, action_dtype, device)
        self._offsets = torch.as_tensor(np.array([[b.d for b in self.barriers]]), dtype=torch.float64,
                                        device=self.device)
        self._low, self._high = low, high

    @classmethod
    def from_env(cls, env: gym.Env, alpha=None, device: Any = "cpu") -> TorchCBFFilter:
        """The filter of ``env``'s contract: its ``model``, action space and (static) barriers at reset."""
        space = env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"TorchCBFFilter needs a Box action space, got {space}")
        env.reset(seed=0)
        safety = read_contract(env, "safety", "TorchCBFFilter")
        return cls(read_contract(env, "model", "TorchCBFFilter"), space.low, space.high, safety.barriers, alpha=alpha,
                   device=device, action_dtype=space.dtype)

    def certify(self, states, actions, offsets=None) -> tuple[Any, dict]:
        """Safe actions ``(E, 1)`` (float64 tensor on ``device``, values of the action dtype) and a report of
        tensors (:class:`~shields.base.ShieldReport`'s keys; ``solver`` a list of names, ``solve_time_s`` the
        mean seconds per sub-env).

        ``states``: ``(E, n)``; ``actions``: ``(E, 1)`` or ``(E,)``, clipped into the bounds first (they must be
        finite: a non-finite action is a ``ValueError``); ``offsets``: ``(E, nb)``, each sub-env's (static) barrier
        offsets ``d``, the barriers' own when omitted.
        """
        start = time.perf_counter()
        torch = self.torch
        states = torch.as_tensor(states, dtype=torch.float64, device=self.device)
        actions = torch.as_tensor(actions, device=self.device).reshape(-1)
        count = actions.shape[0]
        if states.ndim != 2 or states.shape != (count, self.stack.K.shape[1]):
            raise ValueError(f"TorchCBFFilter.certify: states must have shape ({count}, {self.stack.K.shape[1]}), "
                             f"got {tuple(states.shape)}")
        if not bool(torch.isfinite(actions).all()):
            raise ValueError("TorchCBFFilter.certify: actions must be finite")
        u = actions.to(self.kernel.round_dtype).to(torch.float64).clamp(self._low[0], self._high[0])
        if offsets is None:
            d = self._offsets.expand(count, -1)
        else:
            d = torch.as_tensor(offsets, dtype=torch.float64, device=self.device)
            if d.shape != (count, len(self.barriers)):
                raise ValueError(f"TorchCBFFilter.certify: offsets must have shape ({count}, {len(self.barriers)}), "
                                 f"got {tuple(d.shape)}")
        result = self.kernel.certify(states, u, d, d)
        executed, feasible = result.executed.clone(), torch.ones(count, dtype=torch.bool, device=self.device)
        min_residual = result.min_residual.clone()
        names = np.array(["none", "closed-form", "pending"], dtype=object)[result.code.cpu().numpy()]
        pending = torch.nonzero(result.code == PENDING).reshape(-1).cpu().numpy()
        if len(pending):  # conflicting rows: the per-env filter's slack QP and backup action, on the CPU
            cpu = (states[pending].cpu().numpy(), u[pending].cpu().numpy(), d[pending].cpu().numpy())
            for k, e in enumerate(pending):
                barriers = self.barriers if offsets is None else tuple(
                    dataclasses.replace(b, d=float(cpu[2][k, j])) for j, b in enumerate(self.barriers))
                safe, report = self.filter.certify_checked(cpu[0][k], cpu[1][k:k + 1], SafetySpec(barriers, cpu[0][k]))
                executed[e] = float(safe[0])
                feasible[e] = bool(report["feasible"])
                min_residual[e] = float(report["min_residual"])
                names[e] = report["solver"]
        correction = (executed - u).abs()
        batch = {"u_nominal": u[:, None], "u_safe": executed[:, None], "intervened": correction > 0,
                 "correction": correction, "feasible": feasible, "solver": names.tolist(),
                 "solve_time_s": (time.perf_counter() - start) / max(count, 1), "min_residual": min_residual}
        return executed[:, None], batch
