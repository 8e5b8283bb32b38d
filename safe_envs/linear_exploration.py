"""``LinearExploration-v0``: the open-loop unstable plant of chapter 3, (3.37)-(3.38), Table 3.1.

``x' = [[0, 1], [1, 2]] x + [1, 1.5]' u`` with the safe box ``|x1| <= a1 = 1``, ``|x2| <= a2 = 1.4``
and its four affine barriers ``h1 = a1 - x1``, ``h2 = x1 + a1``, ``h3 = a2 - x2``, ``h4 = x2 + a2``.
The eigenvalues of ``A`` are ``1 +- sqrt(2)``: without control the state leaves the box.

Spaces (float32): observation ``x`` (2,), action ``u`` (1,) in ``[-u_max, u_max]``.
Reward: ``-int (x'Qx + u'Ru) dt`` over the step (exact), ``Q = I``, ``R = 1`` (Table 3.1).
The episode is truncated (``info["diverged"] = True``) when ``max|x_i|`` exceeds ``divergence_bound``,
so no overflow or NaN ever reaches the agent. Violations do not end the episode by default.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("LinearExploration-v0")
    >>> obs, info = env.reset(seed=0)
    >>> sorted(info)[:3]
    ['cost', 'diverged', 'h']
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.base import (
    QuadraticStepCost,
    StaticBarriersEnv,
    ZOHStep,
    check_finite_param,
    plain_params,
    positive,
    uniform_box,
)
from safe_envs.canvas import BLUE, DARK, GREY, RED, Canvas
from safe_envs.spec import AffineBarrier, LinearModel, ModelPrior, QuadraticCost
from safe_envs.validation import clip_into

__all__ = ["LinearExplorationParams", "LinearExplorationEnv"]


@dataclass(frozen=True)
class LinearExplorationParams:
    """Parameters of :class:`LinearExplorationEnv`; defaults from (3.37), (3.38) and Table 3.1.

    Any stabilizable linear plant of ``n`` states and ``m`` inputs can be given (``A``, ``B``, ``box``, ``Q``,
    ``alpha`` sized accordingly): chapter 3's method is for any ``n``, ``m``.

    Attributes:
        A: drift matrix of (3.37), row-major nested tuple ``(n, n)``.
        B: input matrix of (3.37): ``(n,)`` for one input or ``(n, m)``.
        a1: half-width of the safe box in ``x1`` (Table 3.1: 1).
        a2: half-width of the safe box in ``x2`` (Table 3.1: 1.4).
        box: half-widths of the safe box for every state; default ``(a1, a2)`` (give it when ``n != 2``).
        u_max: input bound ``|u_j| <= u_max`` (not in the thesis; chosen so the box corners stay
            controllable, e.g. at ``x = (1, -1.4)`` the inputs ``u in [1.2, 1.4]`` keep the state inside).
        Q: state weight of the cost (Table 3.1: identity), diagonal, ``n`` entries.
        R: input weight of the cost (Table 3.1: 1), times the identity.
        init_fraction: initial states are uniform in ``init_fraction`` times the box.
        divergence_bound: truncate the episode when ``max|x_i|`` exceeds this.
        alpha: class-K gains (1/s) suggested to shields for the ``2n`` barriers, in the order
            ``x1 <= a1, x1 >= -a1, x2 <= a2, ...`` (Table 3.1: 40, 40, 10, 10).
        prior_A, prior_B, prior_bound: what a user knows before any data (``env.unwrapped.model_prior``,
            read by :class:`shields.ARCBFShield`; never the plant itself). Default for the thesis' plant:
            the guess ``A0 = [[0.5, 0.5], [0.5, 1.5]]``, ``B0 = [1.5, 1.25]'`` (each entry 0.25-0.5 off the
            truth; its LQR gain stabilizes the true plant, as Algorithm 2 needs of K_0) with Table 3.1's initial
            bounds ``w_bar = 1.8`` on the four entries of ``A``, 1 on ``B1`` and 0.5 on ``B2``. For another plant the
            default is no prior.
    """

    A: tuple = ((0.0, 1.0), (1.0, 2.0))
    B: tuple = (1.0, 1.5)
    a1: float = 1.0
    a2: float = 1.4
    box: tuple | None = None
    u_max: float = 5.0
    Q: tuple | None = None
    R: float = 1.0
    init_fraction: float = 0.5
    divergence_bound: float = 20.0
    alpha: tuple | None = None
    prior_A: tuple | None = None
    prior_B: tuple | None = None
    prior_bound: tuple | None = None

    def __post_init__(self):
        plain_params(self)  # numpy scalars and arrays as the numbers and tuples checked below
        owner = type(self).__name__
        for name in ("a1", "a2", "u_max", "R", "divergence_bound"):
            positive(owner, name, getattr(self, name))
        for name in ("A", "B"):
            check_finite_param(owner, name, getattr(self, name))
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1:
            raise ValueError(f"{owner}.A must be square (n, n), got {self.A!r}")
        n = A.shape[0]
        B = np.asarray(self.B, dtype=float)
        if not (B.shape == (n,) or (B.ndim == 2 and B.shape[0] == n and B.shape[1] >= 1)):
            raise ValueError(f"{owner}.B must be ({n},) or ({n}, m), got {self.B!r}")
        box = np.asarray(self.half_widths, dtype=float)
        if box.shape != (n,) or not np.all(np.isfinite(box)) or np.any(box <= 0):
            raise ValueError(f"{owner}.box must be {n} half-widths > 0, got {self.half_widths!r}")
        q = np.asarray(self.state_weights, dtype=float)
        if q.shape != (n,) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError(f"{owner}.Q must be {n} non-negative diagonal entries, got {self.Q!r}")
        gains = self.gains
        if len(gains) != 2 * n or not all(np.isfinite(a) and a > 0 for a in gains):
            raise ValueError(f"{owner}.alpha must be {2 * n} gains > 0, got {self.alpha!r}")
        if not 0.0 <= self.init_fraction < 1.0:
            raise ValueError(f"{owner}.init_fraction must be in [0, 1), got {self.init_fraction!r}")
        if self.divergence_bound <= float(np.max(box)):
            raise ValueError(
                f"{owner}.divergence_bound must exceed the safe box, got {self.divergence_bound!r}"
            )
        given = [getattr(self, name) is not None for name in ("prior_A", "prior_B", "prior_bound")]
        if any(given) and not all(given):
            raise ValueError(f"{owner}: give prior_A, prior_B and prior_bound together (or none of them)")
        if all(given):
            try:
                prior = ModelPrior(A=self.prior_A, B=self.prior_B, bound=self.prior_bound)
            except ValueError as error:
                raise ValueError(f"{owner}: bad prior: {error}") from error
            if prior.A.shape != (n, n) or prior.B.shape != self.input_matrix.shape:
                raise ValueError(f"{owner}: prior_A, prior_B must have the shapes of A, B")

    @property
    def input_matrix(self) -> np.ndarray:
        B = np.asarray(self.B, dtype=float)
        return B.reshape(-1, 1) if B.ndim == 1 else B

    @property
    def half_widths(self) -> tuple:
        return tuple(self.box) if self.box is not None else (self.a1, self.a2)

    @property
    def state_weights(self) -> tuple:
        return tuple(self.Q) if self.Q is not None else (1.0,) * len(self.A)

    @property
    def gains(self) -> tuple:
        if self.alpha is not None:
            return tuple(self.alpha)
        return (40.0, 40.0, 10.0, 10.0) if len(self.A) == 2 else (10.0,) * (2 * len(self.A))

    @property
    def prior(self) -> ModelPrior | None:
        """The user's prior (see the attributes), or ``None``."""
        if self.prior_A is not None:
            return ModelPrior(A=self.prior_A, B=self.prior_B, bound=self.prior_bound)
        thesis = LinearExplorationParams.__dataclass_fields__
        if self.A == thesis["A"].default and self.B == thesis["B"].default:
            return ModelPrior(A=((0.5, 0.5), (0.5, 1.5)), B=(1.5, 1.25),
                              bound=((1.8, 1.8, 1.0), (1.8, 1.8, 0.5)))
        return None


class LinearExplorationEnv(StaticBarriersEnv):
    """The unstable linear plant of chapter 3 with its safe box (see module docstring)."""

    def __init__(
        self,
        render_mode: str | None = None,
        dt: float = 0.05,
        terminate_on_violation: bool = False,
        **params,
    ):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        self.params = p = LinearExplorationParams(**params)
        A, B = np.array(p.A, dtype=float), p.input_matrix
        n, m = B.shape
        self.model = LinearModel(A=A, B=B, dt=self.dt)
        self.model_prior = p.prior
        self.cost = QuadraticCost(Q=np.diag(p.state_weights), R=p.R * np.eye(m), goal=np.zeros(n))
        self._cost = QuadraticStepCost(self.model.A, self.model.B, self.model.E, self.cost.Q, self.cost.R, self.dt)
        self._zoh = ZOHStep(self.model, self._cost)
        barriers = []
        for i, half in enumerate(p.half_widths):
            unit = np.eye(n)[i]
            barriers.append(AffineBarrier(f"x{i + 1} <= {half:g}", c=-unit, d=half, alpha=p.gains[2 * i]))
            barriers.append(AffineBarrier(f"x{i + 1} >= -{half:g}", c=unit.copy(), d=half, alpha=p.gains[2 * i + 1]))
        self._barriers = tuple(barriers)
        big = np.float32(p.divergence_bound)
        self.observation_space = gym.spaces.Box(-big, big, shape=(n,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.u_max, p.u_max, shape=(m,), dtype=np.float32)
        self._x = np.zeros(n)
        self._start_high = p.init_fraction * np.array(p.half_widths)
        self._start_low = -self._start_high

    def _reset_state(self) -> None:
        self._x = uniform_box(self.np_random, self._start_low, self._start_high)

    def _set_state(self, x: np.ndarray) -> None:
        self._set_vector_state(x, len(self._x))

    def _advance(self, u: np.ndarray) -> float:
        self._x, cost = self._zoh(self._x, u)
        return -cost

    def _observation(self) -> np.ndarray:
        bound = self.params.divergence_bound
        return clip_into(self._x, -bound, bound).astype(np.float32)

    def _diverged(self) -> bool:
        bound = self.params.divergence_bound  # some |x_i| beyond it, in plain floats: a third of numpy's cost
        return any(abs(value) > bound for value in self._x.tolist())

    def _plane(self):
        """Half-widths and the point drawn: the phase plane of ``(x1, x2)`` (``x2 = 0`` for one state)."""
        widths = list(self.params.half_widths[:2]) + [1.0] * (2 - min(2, len(self._x)))
        point = list(self._x[:2]) + [0.0] * (2 - min(2, len(self._x)))
        return np.array(widths), np.array(point)

    def _canvas(self) -> Canvas:
        (a1, a2), _ = self._plane()
        width, height = self.frame_size
        return Canvas(width, height, xlim=(-1.6 * a1, 1.6 * a1), ylim=(-1.6 * a2, 1.6 * a2))

    def _draw(self, canvas: Canvas) -> None:
        widths, point = self._plane()
        a1, a2 = widths
        canvas.rect(-a1, -a2, a1, a2, (235, 245, 235))
        for x in (-a1, a1):
            canvas.vline(x, RED, 2)
        for y in (-a2, a2):
            canvas.hline(y, RED, 2)
        canvas.vline(0.0, GREY)
        canvas.hline(0.0, GREY)
        x1, x2 = np.clip(point, -1.6 * widths, 1.6 * widths)
        canvas.circle(x1, x2, 0.05 * a1, BLUE if np.all(self._barrier_values() >= 0) else DARK)
