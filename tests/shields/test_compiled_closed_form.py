"""The single filter's compiled closed form (:func:`shields.core._compiled_loops.scalar_certify`) against its
plain-float twin (``CBFFilter(kernel="numpy")``): the same executed actions, solvers and residuals bit for bit, on every
kind of
one-input row the shields build, from states across and beyond the safe set, with actions at the pass threshold."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from shields import CBFShield
from shields.core import compiled
from shields.filters.cbf import CBFFilter

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")


def twin_filters(env_id, keep="auto", dtype=None, **kwargs):
    """The shield's filter on both kernels (the same rows: the certified subset on the lane by default)."""
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    shields = [CBFShield(gym.make(env_id, **kwargs), keep=keep, kernel=kernel) for kernel in ("numpy", "numba")]
    filters = [shield.filter for shield in shields]
    if dtype is not None:
        space = env.action_space
        filters = [CBFFilter(env.unwrapped.model, space.low.astype(float), space.high.astype(float),
                             action_dtype=dtype, invariant_set=f.invariant_set, kernel=kernel)
                   for f, kernel in zip(filters, ("numpy", "numba"))]
    assert not filters[0]._compiled and filters[1]._compiled
    return env, filters


def assert_same(reference, compiled_filter, state, action, spec):
    expected, expected_report = reference.certify(state, action, spec)
    got, report = compiled_filter.certify(state, action, spec)
    assert got.dtype == expected.dtype
    np.testing.assert_array_equal(got, expected)
    for key in ("solver", "feasible", "intervened"):
        assert report[key] == expected_report[key], key
    for key in ("min_residual", "correction"):  # bit for bit (NaN-aware)
        np.testing.assert_array_equal(report[key], expected_report[key])
    return expected_report["solver"]


@pytest.mark.parametrize("env_id, keep, dtype", [("LaneKeeping-v0", "auto", None), ("LaneKeeping-v0", "barriers", None),
                                                 ("LinearExploration-v0", "auto", None),
                                                 ("LinearExploration-v0", "auto", np.float64)])
def test_the_compiled_closed_form_is_the_python_one_bit_for_bit(env_id, keep, dtype):
    env, (reference, compiled_filter) = twin_filters(env_id, keep, dtype)
    spec = env.unwrapped.safety
    rng = np.random.default_rng(2)
    n = env.unwrapped.model.state_dim
    space = env.action_space
    scale = np.array([0.5, 1.0, 0.3, 0.5]) if env_id == "LaneKeeping-v0" else np.ones(n)
    solvers = set()
    for k in range(400):
        state = rng.uniform(-1.0, 1.0, size=n) * scale * (1.2 if k % 4 else 2.5)  # across and beyond the safe set
        action = rng.uniform(space.low, space.high).astype(reference.action_dtype)
        solvers.add(assert_same(reference, compiled_filter, state, action, spec))
    assert {"none", "closed-form"} <= solvers
    # the edge: actions a few ulps either side of the threshold the Python path passes unchanged
    edges = 0
    for state in rng.uniform(-0.9, 0.9, size=(20, n)) * scale:
        def passes(u):
            return reference.certify(state, np.array([u], dtype=reference.action_dtype), spec)[1]["solver"] == "none"
        for end in (float(space.low[0]), float(space.high[0])):
            executed, report = reference.certify(state, np.array([end], dtype=reference.action_dtype), spec)
            if report["solver"] != "closed-form" or not passes(float(executed[0])):
                continue
            failing, passing = end, float(executed[0])  # bisect for the pass threshold between them
            for _ in range(60):
                middle = 0.5 * (failing + passing)
                failing, passing = (failing, middle) if passes(middle) else (middle, passing)
            edge = np.array([passing], dtype=reference.action_dtype)
            edges += 1
            for k in range(-3, 4):
                u = edge.copy()
                for _ in range(abs(k)):
                    u = np.nextafter(u, np.array([np.inf if k > 0 else -np.inf], dtype=u.dtype))
                solvers.add(assert_same(reference, compiled_filter, state, u, spec))
    assert edges >= 5  # thresholds inside the bounds were found and compared


def test_the_compiled_closed_form_leaves_what_it_cannot_certify_to_the_general_path():
    """NaN states, far outside (empty intervals): the same answer as the Python path's general one, flagged
    infeasible, never a compiled pass."""
    env, (reference, compiled_filter) = twin_filters("LinearExploration-v0")
    spec = env.unwrapped.safety
    for state in (np.array([np.nan, 0.0]), np.array([50.0, 50.0]), np.array([-50.0, 3.0])):
        expected, expected_report = reference.certify(state, np.array([0.5], dtype=np.float32), spec)
        got, report = compiled_filter.certify(state, np.array([0.5], dtype=np.float32), spec)
        np.testing.assert_array_equal(got, expected)
        assert report["solver"] == expected_report["solver"]
        assert not report["feasible"] and not expected_report["feasible"]


def test_a_shielded_episode_is_the_same_on_either_kernel():
    """The lane under its default shield (the certified subset's 36 rows), 400 steps of random actions: the same
    observations, rewards and reports."""
    runs = []
    for kernel in ("numpy", "numba"):
        env = CBFShield(gym.make("LaneKeeping-v0"), kernel=kernel)
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(3)
        trace = [obs]
        for _ in range(400):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, size=1).astype(np.float32) *
                                                                env.action_space.high)
            trace.append(np.concatenate([obs, [reward, info["shield"]["min_residual"]]]))
            if terminated or truncated:
                obs, _ = env.reset()
        runs.append((np.concatenate(trace), env.interventions))
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    assert runs[1][1] == runs[0][1] > 0


def test_a_kernel_choice_that_is_not_offered_is_refused_by_the_single_shield():
    with pytest.raises(ValueError, match="kernel='cuda'"):
        CBFShield(gym.make("LaneKeeping-v0"), kernel="cuda")


def test_without_a_writable_cache_the_loops_compile_in_memory(monkeypatch):
    """numba refuses ``cache=True`` where it finds no writable place (a read-only install, no user cache): the
    loops are then compiled without the cache instead of failing the shield."""
    import numba

    from shields.core import _compiled_loops as compiled_loops

    real = numba.njit

    def refusing(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'f.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", refusing)

    def twice(x):
        return 2.0 * x

    assert compiled_loops.compile(twice)(1.5) == 3.0


def test_the_compiled_halfspace_test_is_the_numpy_one_bit_for_bit():
    """The certified flag's containment test (:func:`shields.certificate.halfspaces_hold`) and its compiled twin
    agree on states placed on a halfspace's boundary to the last bit (one ulp inside, on it, one ulp outside), in
    every dimension where the twin is used, with NaN outside. Summed in the reverse order, some of these decisions
    change: the boundaries tested are ones where the order of the sum matters."""
    from shields.certificate import halfspaces_hold
    from shields.certificate.types import halfspaces_test
    from shields.core._compiled_loops import halfspaces_hold as compiled_test

    rng = np.random.default_rng(7)
    order_matters = 0
    for dim in range(1, 8):
        assert halfspaces_test(dim) is compiled_test
        for _ in range(300):
            A = rng.normal(size=(5, dim)) * 10.0 ** rng.uniform(-3, 3, size=(5, dim))
            x = rng.normal(size=dim) * 10.0 ** rng.uniform(-3, 3)
            exact = (A * x).sum(axis=1)
            for shift in (-np.inf, 0.0, np.inf):
                bound = np.nextafter(exact, shift) if shift else exact.copy()
                bound[1:] += 1.0  # only the first row is on its boundary
                expected = halfspaces_hold(A, bound, x)
                assert compiled_test(A, bound, x) == expected
                reverse = (A * x)[:, ::-1].cumsum(axis=1)[:, -1]
                order_matters += bool(np.all(reverse <= bound)) != expected
        x_nan = np.full(dim, np.nan)
        assert not halfspaces_hold(A, bound, x_nan) and not compiled_test(A, bound, x_nan)
    assert halfspaces_test(8) is halfspaces_hold  # numpy sums 8 or more pairwise: the twin would round otherwise
    assert order_matters > 0


@pytest.mark.parametrize("compiled_batch", [True, False])
def test_the_vector_shields_containment_is_the_single_shields_bit_for_bit(compiled_batch, monkeypatch):
    """``Polytope.contains_batch`` (the vector shields' certified flag on a static set) answers as ``contains``
    does for each state (the single shield's), on states one ulp either side of a halfspace's boundary at the
    default tolerance, in dimensions 1-9, NaN states and several chunks included, compiled and on numpy's column
    sums. The BLAS product it replaced answers otherwise on some of them (so the comparison can fail)."""
    from shields.certificate import Polytope
    from shields.core.tolerances import LP_TOLERANCE

    if not compiled_batch:
        monkeypatch.setattr(compiled, "AVAILABLE", False)

    rng = np.random.default_rng(8)
    blas_differs = 0
    for dim in range(1, 10):
        A = rng.normal(size=(6, dim)) * 10.0 ** rng.uniform(-3, 3, size=(6, dim))
        b = rng.normal(size=6)
        polytope = Polytope(A, b, tuple(f"row {k}" for k in range(6)))
        bound = b + LP_TOLERANCE * (1.0 + np.abs(b))
        states = rng.normal(size=(400, dim)) * 10.0 ** rng.uniform(-3, 3, size=(400, 1))
        exact = (A[0] * states).sum(axis=1)  # scale each state so that row 0 lands on its bound, then nudge it
        states *= (bound[0] / np.where(exact == 0.0, 1.0, exact))[:, None]
        states[rng.random(400) < 0.5] *= 1.0 + 4e-16 * rng.choice([-1.0, 1.0], size=(1, 1))
        states[7] = np.nan
        batch = polytope.contains_batch(states, chunk=64)
        expected = [polytope.contains(x) for x in states]
        assert batch.tolist() == expected
        slack = A @ states.T - b[:, None]  # the old batched test
        blas = np.all(slack <= LP_TOLERANCE * (1.0 + np.abs(b))[:, None], axis=0)
        blas_differs += int(np.count_nonzero(blas != np.array(expected)))
    assert blas_differs > 0
    with pytest.raises(ValueError, match="shape"):
        polytope.contains_batch(np.zeros((3, dim + 1)))
