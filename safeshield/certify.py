"""``safeshield certify``: where a shield's guarantee holds on an env, and whether the env's resets lie there.

:func:`certify_env` builds the shield, reads its :class:`~shields.certificate.Certificate`, draws the env's
reset distribution (``resets`` seeded resets) and counts the starts from which the certificate holds. With an
output directory it writes one PNG per pair of state coordinates: the slice of the certified set (through the
mean reset state, or the set's centre when that is outside) over the slice of the safe set, with the reset
states projected on it.

Example:
    >>> result = certify_env("LinearExploration-v0", resets=20)
    >>> result.passed, result.resets_inside
    (True, 20)
"""

from __future__ import annotations

import io
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401 - registers the ids
from safe_envs.spec import read_contract
from safeshield.storage import atomic_write_bytes
from shields.certificate import Certificate, MovingSubset, no_certificate
from shields.registry import check_applicable, make_shield

__all__ = ["CertifyError", "CertifyResult", "certify_env", "motion_assumption"]

GRID = 161
"""Points per axis of a slice's picture."""


class CertifyError(ValueError):
    """Bad input to :func:`certify_env` (an unknown env, a shield that does not apply)."""


@dataclass
class CertifyResult:
    """What :func:`certify_env` found."""

    env_id: str
    shield: str
    certificate: Certificate
    resets: int
    resets_inside: int
    pictures: list = field(default_factory=list)
    no_pictures: str = ""  # why --out wrote none
    motion: dict | None = None  # how often the moving barriers' assumption held (envs with barrier_motion)

    @property
    def passed(self) -> bool:
        """Certified, and every drawn reset state inside the certified set."""
        return self.certificate.certified and self.resets_inside == self.resets

    def summary(self) -> str:
        lines = [f"{self.env_id} under {self.shield}:", self.certificate.summary(),
                 f"resets inside the certified set: {self.resets_inside} of {self.resets}"]
        if self.motion is not None:
            m = self.motion
            outside = (f", {m['appearances_outside']} outside their viable set" if "appearances_outside" in m else "")
            lines.append(f"motion assumption, {m['episodes']} uniform-agent episodes ({m['steps']} steps): offsets "
                         f"outside their rate bounds on {m['rate_violations']} barrier-steps of {m['barrier_steps']}; "
                         f"{m['appearances_negative']} of {m['appearances']} barriers started to apply at h < 0"
                         f"{outside}")
        lines.extend(f"wrote {path}" for path in self.pictures)
        if self.no_pictures:
            lines.append(f"no pictures written: {self.no_pictures}")
        return "\n".join(lines)


def certify_env(env_id: str, shield: str = "cbf", env_kwargs: dict | None = None, shield_kwargs: dict | None = None,
                resets: int = 200, out: Path | str | None = None) -> CertifyResult:
    """Certify ``shield`` on ``env_id`` (see the module docstring)."""
    try:
        env = gym.make(env_id, **(env_kwargs or {}))
    except gym.error.Error as error:
        raise CertifyError(f"cannot make {env_id!r}: {error}") from None
    try:
        check_applicable(shield, env)
    except ValueError as error:
        raise CertifyError(str(error)) from None
    try:
        shielded = make_shield(shield, env, **(shield_kwargs or {}))
    except (TypeError, ValueError) as error:
        raise CertifyError(f"shield {shield!r} with {shield_kwargs or {}}: {error}") from None
    certificate = getattr(shielded, "certificate", None) or no_certificate(f"{shield} has no certificate")
    states = []
    for seed in range(resets):
        shielded.reset(seed=seed)
        spec = read_contract(shielded, "safety", "certify")
        states.append((np.array(spec.state, dtype=np.float64), spec))
    inside = sum(certificate.holds(state, spec) for state, spec in states)
    result = CertifyResult(env_id, shield, certificate, resets, int(inside))
    motions = read_contract(env, "barrier_motion", "certify", required=False)
    if motions:
        result.motion = motion_assumption(shielded, {m.name: m for m in motions}, episodes=10,
                                          viable_sets=certificate.moving_sets)
    if out is not None and (certificate.region is not None or
                            (certificate.set is not None and certificate.set.A.shape[0])):
        barriers = read_contract(env, "barriers", "certify", required=False) or ()
        result.pictures = _pictures(certificate, tuple(barriers), np.array([s for s, _ in states]), Path(out), env_id)
    if out is not None and not result.pictures:
        result.no_pictures = ("the certified set is unbounded (moving barriers: examples/viable_set_figure.py draws "
                              "the urban crossing's)" if certificate.set is not None and certificate.set.A.shape[0]
                              else "there is no certified set")
    return result


def motion_assumption(env: gym.Env, motions: dict, episodes: int = 10, seed: int = 0,
                      viable_sets: MovingSubset | None = None) -> dict:
    """How often :class:`~safe_envs.spec.BarrierMotion`'s assumption holds on ``env`` under a uniform agent:
    barrier-steps whose offset moved outside its rate bounds, and barriers that started to apply at ``h < 0``;
    with ``viable_sets`` (a certificate's ``moving_sets``), also those that started outside their viable set
    (``appearances_outside``), which the subset's certificate assumes never happens."""
    dt = float(read_contract(env, "dt", "certify"))
    counts = dict(episodes=episodes, steps=0, barrier_steps=0, rate_violations=0, appearances=0,
                  appearances_negative=0)
    if viable_sets is not None:
        counts["appearances_outside"] = 0
    rng = np.random.default_rng(seed)
    space = cast(gym.spaces.Box, env.action_space)
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        present: set = set()
        while True:
            spec = read_contract(env, "safety", "certify")
            for barrier in spec.barriers:
                motion = motions.get(barrier.name)
                if motion is None:
                    continue
                counts["barrier_steps"] += 1
                rate = (barrier.offset_next - barrier.d) / dt
                slack = 1e-9 * (1.0 + abs(rate))
                counts["rate_violations"] += int(not motion.rate_low - slack <= rate <= motion.rate_high + slack)
                if barrier.name not in present:
                    counts["appearances"] += 1
                    counts["appearances_negative"] += int(barrier.value(spec.state) < 0)
                    if viable_sets is not None:
                        counts["appearances_outside"] += int(not viable_sets.contains(spec.state, (barrier,)))
            present = {barrier.name for barrier in spec.barriers}
            _, _, terminated, truncated, _ = env.step(rng.uniform(space.low, space.high).astype(space.dtype))
            counts["steps"] += 1
            if terminated or truncated:
                break
    return counts


def _pictures(certificate: Certificate, barriers: tuple, resets: np.ndarray, out: Path, env_id: str) -> list[Path]:
    polytope, region = certificate.set, certificate.region
    if region is not None:  # a set that is not a polytope (a nonlinear proof): its extent from a coarse scan
        dim = region.low.size
        low, high = _region_extent(region)
        centre = resets.mean(axis=0) if len(resets) and region.contains(resets.mean(axis=0)) else 0.5 * (low + high)

        def inside(points: np.ndarray) -> np.ndarray:
            return np.array([region.contains(x) for x in points], dtype=bool)
    elif polytope is not None:
        dim = polytope.dim
        low, high = polytope.bounds()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            return []
        centre = resets.mean(axis=0) if len(resets) and polytope.contains(resets.mean(axis=0)) else \
            polytope.chebyshev_centre()

        def inside(points: np.ndarray) -> np.ndarray:
            return np.all(points @ polytope.A.T <= polytope.b, axis=1)
    else:
        return []
    paths = []
    for i, j in itertools.combinations(range(dim), 2):
        path = out / f"certified_set_x{i + 1}_x{j + 1}.png"
        atomic_write_bytes(path, _slice_png(inside, barriers, resets, centre, low, high, i, j, env_id))
        paths.append(path)
    return paths


def _region_extent(region: Any, points: int = 41) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of a region's states on a ``points``-per-axis grid of its state box (at most 20,000 points
    drawn uniformly beyond 3 states), one grid step wider on each side; the state box when none is inside."""
    low, high = region.low, region.high
    rng = np.random.default_rng(0)
    grid = (np.stack(np.meshgrid(*[np.linspace(a, b, points) for a, b in zip(low, high)]), -1).reshape(-1, low.size)
            if low.size <= 3 else rng.uniform(low, high, size=(20_000, low.size)))
    found = np.array([x for x in grid if region.contains(x)])
    if not len(found):
        return low, high
    step = (high - low) / (points - 1)
    return np.maximum(found.min(axis=0) - step, low), np.minimum(found.max(axis=0) + step, high)


def _slice_png(inside, barriers, resets, centre, low, high, i, j, env_id) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pad_i, pad_j = 0.15 * (high[i] - low[i]), 0.15 * (high[j] - low[j])
    xs = np.linspace(low[i] - pad_i, high[i] + pad_i, GRID)
    ys = np.linspace(low[j] - pad_j, high[j] + pad_j, GRID)
    X, Y = np.meshgrid(xs, ys)
    points = np.repeat(centre[None], X.size, axis=0)
    points[:, i], points[:, j] = X.ravel(), Y.ravel()
    certified = inside(points).reshape(X.shape)
    safe = np.ones(X.size, dtype=bool)
    for barrier in barriers:
        values = points @ barrier.c + barrier.d if getattr(barrier, "affine", False) else \
            np.array([barrier.value(x) for x in points])
        safe &= values >= 0
    figure, axis = plt.subplots(figsize=(5.2, 4.4), dpi=110)
    axis.contourf(X, Y, safe.reshape(X.shape).astype(float), levels=[0.5, 1.5], colors=["#cfe3f5"])
    axis.contourf(X, Y, certified.astype(float), levels=[0.5, 1.5], colors=["#2b7bba"], alpha=0.8)
    axis.scatter(resets[:, i], resets[:, j], s=6, color="#d95f02", label="reset states (projected)", zorder=3)
    axis.set_xlabel(f"x{i + 1}")
    axis.set_ylabel(f"x{j + 1}")
    others = ", ".join(f"x{k + 1} = {centre[k]:.3g}" for k in range(len(centre)) if k not in (i, j))
    axis.set_title(f"{env_id}: certified set (dark) in the safe set (light)" + (f"\nslice at {others}" if others
                                                                                else ""), fontsize=9)
    axis.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    return buffer.getvalue()
