"""Section 14: the nonlinear shield against its peer, cbfpy (the JAX CBF library; the ``bench`` extra), per call.

Three problems, each solved by both on the same states and nominal actions, timed alternately in one process:

* a planar double integrator (``p'' = u``, ``|u_i| <= 1``) and a disc of radius 1 at the origin (relative degree 2);
* ``UnicycleObstacles-v0``'s unicycle among its three discs (relative degree 1 in the speed);
* a planar single integrator (``p' = u``, ``|u_i| <= 1``) and a disc of radius 1.

What each side does per call differs, and the case text says so. Ours (``NonlinearCBFFilter.certify``) builds the
discrete-time rows on the model's own step, solves, refines, and checks the executed action on the model's step
(a ``feasible=False`` flag where no action meets the rows). cbfpy (``CBF.safety_filter``, jitted) solves the
continuous-time CBF-QP with the Lie derivatives at the state, relaxed (a slack on infeasibility, not reported),
and checks nothing on a step. Both backends run: qpax (cbfpy's default) and elastiqp (its faster CPU one, float64).
"""

from __future__ import annotations

import math
import sys
import warnings

import numpy as np

from benchmarks.harness import Row, Settings, compare_timings, section

PROBLEMS = ("double integrator, a disc", "unicycle, three discs", "single integrator, a disc")


def _ours(problem: str):
    """``(filter, spec_of(x), states, nominals)`` of our side."""
    import gymnasium as gym

    import safe_envs  # noqa: F401
    from safe_envs.spec import Barrier, LinearModel, SafetySpec
    from shields import CBFShield
    from shields.filters.nonlinear import NonlinearCBFFilter

    rng = np.random.default_rng(0)
    if problem.startswith("unicycle"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = CBFShield(gym.make("UnicycleObstacles-v0"))
        env.reset(seed=0)
        discs = env.unwrapped.obstacles
        states, nominals = [], []
        while len(states) < 64:
            ox, oy, r = discs[rng.integers(len(discs))]
            angle, distance = rng.uniform(0, 2 * np.pi), r + rng.uniform(0.02, 0.3)
            x = np.array([ox + distance * math.cos(angle), oy + distance * math.sin(angle), angle + math.pi])
            if all(math.hypot(x[0] - a, x[1] - b) > c for a, b, c in discs):
                states.append(x)
                nominals.append(np.array([1.0, rng.uniform(-2, 2)]))  # full speed, heading at the disc
        spec = env.unwrapped.safety

        def spec_of(x):
            return SafetySpec(spec.barriers, state=x)

        return env.filter, spec_of, states, nominals
    second_order = problem.startswith("double")
    n = 4 if second_order else 2
    A = np.zeros((n, n))
    B = np.zeros((n, 2))
    if second_order:
        A[0, 2] = A[1, 3] = 1.0
        B[2, 0] = B[3, 1] = 1.0
    else:
        B[:] = np.eye(2)
    model = LinearModel(A=A, B=B, dt=0.1)
    disc = Barrier("|p| >= 1", h=lambda x: (x[0] ** 2 + x[1] ** 2) ** 0.5 - 1.0, alpha=2.0)
    filt = NonlinearCBFFilter(model, low=[-1.0, -1.0], high=[1.0, 1.0], alpha=2.0)
    states, nominals = [], []
    while len(states) < 64:
        angle = rng.uniform(0, 2 * np.pi)
        radius = rng.uniform(1.2, 1.8) if second_order else rng.uniform(1.02, 1.3)
        inward = -np.array([math.cos(angle), math.sin(angle)])
        x = -radius * inward
        if second_order:
            x = np.concatenate([x, 0.3 * inward])  # moving toward the disc
        spec = SafetySpec((disc,), state=x)
        rows, _, _ = filt.rows_at(x, spec)
        if np.all(rows.stages >= 0.0):
            states.append(x)
            nominals.append(inward)  # full push into the disc

    def spec_of(x):
        return SafetySpec((disc,), state=x)

    return filt, spec_of, states, nominals


def _cbfpy(problem: str, backend: str):
    """cbfpy's ``CBF`` for the problem (``alpha(h) = 2 h``, as our gain of 2 1/s)."""
    import jax.numpy as jnp
    from cbfpy import CBF, CBFConfig

    options = {"backend": backend, "solver_tol": 1e-6 if backend == "elastiqp" else 1e-3}
    if problem.startswith("unicycle"):
        discs = jnp.array([(-1.5, 0.0, 0.8), (1.5, 0.3, 0.7), (0.0, -1.5, 0.6)])

        class Unicycle(CBFConfig):
            def __init__(self):
                super().__init__(n=3, m=2, u_min=jnp.array([-1.0, -2.0]), u_max=jnp.array([1.0, 2.0]), **options)

            def f(self, z):
                return jnp.zeros(3)

            def g(self, z):
                return jnp.array([[jnp.cos(z[2]), 0.0], [jnp.sin(z[2]), 0.0], [0.0, 1.0]])

            def h_1(self, z):
                return jnp.linalg.norm(z[:2] - discs[:, :2], axis=1) - discs[:, 2]

            def alpha(self, h):
                return 2.0 * h

        return CBF.from_config(Unicycle())
    second_order = problem.startswith("double")

    class Integrator(CBFConfig):
        def __init__(self):
            super().__init__(n=4 if second_order else 2, m=2, u_min=-jnp.ones(2), u_max=jnp.ones(2), **options)

        def f(self, z):
            return jnp.concatenate([z[2:], jnp.zeros(2)]) if second_order else jnp.zeros(2)

        def g(self, z):
            return jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]) if second_order else jnp.eye(2)

        def h_1(self, z):
            return jnp.zeros(0) if second_order else jnp.array([jnp.linalg.norm(z[:2]) - 1.0])

        def h_2(self, z):
            return jnp.array([jnp.linalg.norm(z[:2]) - 1.0]) if second_order else jnp.zeros(0)

        def alpha(self, h):
            return 2.0 * h

        def alpha_2(self, h_2):
            return 2.0 * h_2

    return CBF.from_config(Integrator())


def bench_peers(rows: list, repeats: int, inner: int) -> None:
    """Per-call latency of ours against cbfpy with each backend, on each problem (module docstring)."""
    try:
        import jax
    except ImportError:
        print("cbfpy is not installed: section 14 is skipped (pip install 'safe-cbf-shields[bench]')", file=sys.stderr)
        return
    jax.config.update("jax_enable_x64", True)  # elastiqp runs in float64 only
    for problem in PROBLEMS:
        filt, spec_of, states, nominals = _ours(problem)
        specs = [spec_of(x) for x in states]
        nominal32 = [u.astype(np.float32) for u in nominals]
        state = {"k": 0}

        def ours():
            k = state["k"] % len(states)
            state["k"] += 1
            filt.certify(states[k], nominal32[k], specs[k])

        corrected = sum(filt.certify(x, u, s)[1]["intervened"] for x, u, s in zip(states, nominal32, specs))
        for backend in ("qpax", "elastiqp"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cbf = _cbfpy(problem, backend)
            zs = [jax.numpy.asarray(x) for x in states]
            us = [jax.numpy.asarray(u) for u in nominals]
            np.asarray(cbf.safety_filter(zs[0], us[0]))  # compile once, outside the timing
            peer_state = {"k": 0}

            def peer():
                k = peer_state["k"] % len(zs)
                peer_state["k"] += 1
                np.asarray(cbf.safety_filter(zs[k], us[k]))  # to numpy, as an env needs the action

            result = compare_timings(ours, peer, repeats, inner)
            rows.append(Row("14 peers", f"{problem}, {corrected} of {len(states)} states corrected",
                            "ours: NonlinearCBFFilter.certify (rows on the model's step, refined, checked)",
                            f"cbfpy {backend}: CBF.safety_filter (continuous-time, relaxed, unchecked)",
                            *result, repeats))


@section("peers", "the nonlinear shield against cbfpy per call (needs the bench extra)", number=14)
def run(rows: list, settings: Settings) -> None:
    bench_peers(rows, settings.repeats, settings.inner)
