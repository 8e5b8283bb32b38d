"""One run of a sweep: train an SB3 algorithm on an env, with or without a shield, then evaluate it.

:func:`execute_run` is what a worker process (local or Ray) executes. It trains in a private temporary
directory and returns the run's files as bytes, so the driver alone writes the results (atomically, see
:mod:`safeshield.storage`) and a Ray cluster needs no shared filesystem.

The trained policy is evaluated in the configuration it was trained in (with its shield), deterministic
actions, on ``eval_episodes`` seeds disjoint from the training seeds (``eval.csv``); a policy trained under a
shield is also evaluated without it on the same seeds (``eval_unshielded.csv``): did the policy itself learn
to be safe, or does it lean on the shield?
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safeshield.records import EPISODE_COLUMNS, EVAL_COLUMNS, EpisodeRecorder, rows_to_csv
from shields.registry import make_shield

__all__ = ["EVAL_SEED_OFFSET", "RunSpec", "evaluate_policy_rows", "execute_run", "expected_steps", "make_run_env",
           "make_train_env", "native_training", "shield_label"]

EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episode ``i`` of the run with seed ``s`` resets with ``EVAL_SEED_OFFSET + 1000 s + i``."""


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines a run's results (its hash names the run's configuration).

    Attributes:
        env_id: Gymnasium id (``"LaneKeeping-v0"`` or ``"module:Id"``).
        algo: SB3 algorithm name.
        shield: shield name (:data:`shields.registry.SHIELDS`).
        seed: training seed (SB3's ``seed``, hence the env's reset seeds).
        steps: training budget in env steps.
        eval_episodes: evaluation episodes after training.
        hyperparams: SB3 keyword arguments (plus ``action_noise_std``).
        env_kwargs: arguments of ``gym.make``.
        shield_kwargs: arguments of the shield's constructor (``penalty`` mode: its ``intervention_penalty``).
        shield_mode: what the learner trains on, :data:`shields.registry.SHIELD_MODES`: ``"proposed"``,
            ``"executed"`` or ``"penalty"``.
        deterministic: one torch thread and deterministic torch algorithms (bit-identical records).
        torch_threads: torch threads when not ``deterministic`` (0: leave torch's default).
        n_envs: sub-envs trained on at once (:func:`make_train_env`); evaluation is on the single env.
        cost_limit: the comparison's budget of expected cost per episode (``None``: none given); the summary counts
            the evaluation episodes over it.
    """

    env_id: str
    algo: str
    shield: str
    seed: int
    steps: int
    eval_episodes: int = 10
    hyperparams: dict = field(default_factory=dict)
    env_kwargs: dict = field(default_factory=dict)
    shield_kwargs: dict = field(default_factory=dict)
    deterministic: bool = False
    torch_threads: int = 0
    shield_mode: str = "proposed"
    n_envs: int = 1
    cost_limit: float | None = None

    @property
    def name(self) -> str:
        """Directory name: ``<env>__<algo>__<shield label>__seed<k>`` (:func:`shield_label`)."""
        env = self.env_id.split(":")[-1]
        return f"{env}__{self.algo}__{shield_label(self.config)}__seed{self.seed}"

    @property
    def config(self) -> dict:
        """The spec as JSON-ready data, without the thread count (it does not change results) and without the
        default ``shield_mode``, ``n_envs`` and ``cost_limit`` (so runs written before them keep their configuration
        hash)."""
        data = asdict(self)
        data.pop("torch_threads")
        if data["cost_limit"] is None:
            data.pop("cost_limit")
        if data["shield_mode"] == "proposed":
            data.pop("shield_mode")
        if data["n_envs"] == 1:
            data.pop("n_envs")
        return data

    @property
    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.config, sort_keys=True, default=repr).encode()).hexdigest()[:16]


def shield_label(config: dict) -> str:
    """How a run's shield and training mode are named in tables, plots and directories.

    ``"cbf"`` (proposed actions), ``"cbf-executed"``, ``"cbf-penalty1"`` (``k = 1``).
    """
    mode = config.get("shield_mode", "proposed")
    if mode == "executed":
        return f"{config['shield']}-executed"
    if mode == "penalty":
        return f"{config['shield']}-penalty{config['shield_kwargs']['intervention_penalty']:g}"
    return config["shield"]


def expected_steps(spec: RunSpec) -> int:
    """The env steps the run will take: on-policy algorithms finish their last rollout of ``n_steps``."""
    from agents.registry import CONTROLLERS

    if spec.algo in CONTROLLERS:
        return 0
    from safeshield.hyperparams import algorithm_class, init_parameter

    parameter = init_parameter(algorithm_class(spec.algo), "n_steps")
    if parameter is None:
        return spec.steps
    rollout = int(spec.hyperparams.get("n_steps", parameter.default)) * spec.n_envs
    return -(-spec.steps // rollout) * rollout


def make_run_env(spec: RunSpec) -> EpisodeRecorder:
    """``EpisodeRecorder(shield(gym.make(env_id, **env_kwargs)))`` for ``spec``."""
    env = gym.make(spec.env_id, **spec.env_kwargs)
    return EpisodeRecorder(make_shield(spec.shield, env, **spec.shield_kwargs))


def native_training(spec: RunSpec) -> bool:
    """Whether ``--n-envs`` trains ``spec`` on the env's native vector env (:mod:`safe_envs.native_sb3`): the env
    has a ``vector_entry_point`` and the shield is ``none`` or ``cbf`` (batched by
    :class:`~shields.VecCBFShield`) in the proposed or executed mode, with no shield arguments."""
    from safe_envs import VECTOR_ENTRY_POINTS

    return (spec.env_id in VECTOR_ENTRY_POINTS and spec.shield in ("none", "cbf") and not spec.shield_kwargs
            and spec.shield_mode in ("proposed", "executed"))


def make_train_env(spec: RunSpec):
    """The env a run trains on: :func:`make_run_env` for one env; for ``n_envs > 1`` an SB3 ``VecEnv`` in a
    :class:`~safeshield.vec_records.VecEpisodeRecorder`: the native vector env (under
    :class:`~shields.VecCBFShield` for ``cbf``) where :func:`native_training` allows, else a ``DummyVecEnv`` of
    ``n_envs`` shielded single envs. SB3 seeds sub-env ``i`` with ``seed + i`` either way."""
    if spec.n_envs == 1:
        return make_run_env(spec)
    from safeshield.vec_records import VecEpisodeRecorder

    if native_training(spec):
        from safe_envs.native_sb3 import make_native_vec_env

        venv = make_native_vec_env(spec.env_id, spec.n_envs, monitor=False, **spec.env_kwargs)
        if spec.shield == "cbf":
            from shields import VecCBFShield

            venv = VecCBFShield(venv)
        return VecEpisodeRecorder(venv)
    from stable_baselines3.common.vec_env import DummyVecEnv

    def make():
        return make_shield(spec.shield, gym.make(spec.env_id, **spec.env_kwargs), **spec.shield_kwargs)

    return VecEpisodeRecorder(DummyVecEnv([make] * spec.n_envs))


def evaluate_policy_rows(policy, make_env: Callable[[], EpisodeRecorder], seeds, deterministic: bool = True):
    """Run one episode per seed with ``policy.predict``; return :data:`EVAL_COLUMNS` rows."""
    env = make_env()
    rows = []
    try:
        for episode, seed in enumerate(seeds):
            obs, _ = env.reset(seed=int(seed))
            while True:
                action, _ = policy.predict(obs, deterministic=deterministic)
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            row = env.rows[-1]
            rows.append({"episode": episode, "seed": int(seed), **{c: row[c] for c in EVAL_COLUMNS[2:]}})
    finally:
        env.close()
    return rows


def _configure_torch(spec: RunSpec) -> None:
    import torch

    if spec.deterministic:
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True)
    elif spec.torch_threads > 0:
        torch.set_num_threads(spec.torch_threads)


def _build_model(spec: RunSpec, env: gym.Env, tensorboard_dir: str):
    from safeshield.hyperparams import algorithm_class

    kwargs: dict[str, Any] = dict(spec.hyperparams)
    noise = kwargs.pop("action_noise_std", None)
    if noise:
        from stable_baselines3.common.noise import NormalActionNoise

        space = env.action_space
        half_range = (space.high - space.low) / 2.0  # type: ignore[attr-defined]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(space.shape), noise * half_range)  # type: ignore[type-var]
    cls = algorithm_class(spec.algo)
    return cls("MlpPolicy", env, seed=spec.seed, verbose=0, device="cpu", tensorboard_log=tensorboard_dir, **kwargs)


def _progress_callback(report: Callable[[int], None], total: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class ProgressReport(BaseCallback):
        """Report ``num_timesteps`` about 50 times per run."""

        def __init__(self):
            super().__init__()
            self.every = max(1, total // 50)

        def _on_step(self) -> bool:
            if self.num_timesteps % self.every == 0:
                report(self.num_timesteps)
            return True

    return ProgressReport()


def _evaluation_files(spec: RunSpec, policy) -> dict:
    """``eval.csv`` (with the run's shield) and ``eval_unshielded.csv`` (same seeds, no shield)."""
    eval_seeds = [EVAL_SEED_OFFSET + 1000 * spec.seed + i for i in range(spec.eval_episodes)]
    eval_rows = evaluate_policy_rows(policy, lambda: make_run_env(spec), eval_seeds)
    bare = replace(spec, shield="none", shield_kwargs={}, shield_mode="proposed")
    if spec.shield == "none":
        bare_rows = eval_rows
    else:
        bare_rows = evaluate_policy_rows(policy, lambda: make_run_env(bare), eval_seeds)
    return {"eval.csv": rows_to_csv(eval_rows, EVAL_COLUMNS),
            "eval_unshielded.csv": rows_to_csv(bare_rows, EVAL_COLUMNS)}


def _execute_controller(spec: RunSpec, start: float) -> dict:
    """A baseline run: build the ``agents`` controller ``spec.algo`` for the env (no SB3 training), evaluate it."""
    from agents.registry import make_controller

    env = gym.make(spec.env_id, **spec.env_kwargs)
    controller = make_controller(spec.algo, env, seed=spec.seed)
    env.close()
    build_time = time.perf_counter() - start
    files = {"episodes.csv": rows_to_csv([], EPISODE_COLUMNS), **_evaluation_files(spec, controller)}
    result = {"train_steps": 0, "train_time_s": build_time, "wall_time_s": time.perf_counter() - start,
              "host": platform.node()}
    return {"files": files, "result": result}


def execute_run(spec: RunSpec, report: Callable[[int], None] = lambda steps: None) -> dict:
    """Train and evaluate ``spec``; return ``{"files": {path: bytes}, "result": {...}}`` without touching the output.

    ``report(steps_done)`` is called during training (for progress bars). When ``spec.algo`` names an
    ``agents`` controller (:data:`agents.registry.CONTROLLERS`) instead of an SB3 algorithm, the run builds
    that controller and evaluates it (a baseline; ``episodes.csv`` is then empty).
    """
    from agents.registry import CONTROLLERS

    start = time.perf_counter()
    if spec.algo in CONTROLLERS:
        payload = _execute_controller(spec, start)
        report(spec.steps)
        return payload

    from stable_baselines3.common.callbacks import CallbackList

    from shields.integrations.callbacks import ShieldLoggerCallback

    _configure_torch(spec)
    with tempfile.TemporaryDirectory(prefix="safeshield-run-") as scratch:
        env = make_train_env(spec)
        model = _build_model(spec, env, os.path.join(scratch, "tensorboard"))
        callbacks = [ShieldLoggerCallback(), _progress_callback(report, spec.steps)]
        if spec.shield_mode == "executed":
            from shields.integrations.training_modes import ExecutedActionCallback

            callbacks.insert(0, ExecutedActionCallback())
        callback = CallbackList(callbacks)
        model.learn(total_timesteps=spec.steps, callback=callback, tb_log_name=spec.algo)
        env.finish_partial()
        train_time = time.perf_counter() - start
        report(model.num_timesteps)
        model.save(os.path.join(scratch, "model.zip"))
        files = {"episodes.csv": rows_to_csv(env.rows, EPISODE_COLUMNS), **_evaluation_files(spec, model)}
        env.close()
        for path in Path(scratch).rglob("*"):
            if path.is_file():
                files[path.relative_to(scratch).as_posix()] = path.read_bytes()
    result = {
        "train_steps": int(model.num_timesteps),
        "train_time_s": train_time,
        "wall_time_s": time.perf_counter() - start,
        "host": platform.node(),
    }
    if hasattr(model, "lagrange_multiplier"):  # the Lagrangian baselines: their final multiplier
        result["lagrange_multiplier"] = float(model.lagrange_multiplier)
    return {"files": files, "result": result}
