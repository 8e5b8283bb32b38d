"""The one-input batched kernel: the per-env filter's answers, its edge cases, the compiled and the torch paths equal
to numpy, and the native vector env read as arrays. The tests of the kernel's answers run on both the numpy and the
compiled (numba) kernel."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.spec import AffineBarrier, SafetySpec
from shields import BatchCBFFilter, VectorCBFShield
from shields.core import compiled
from shields.core.batch_kernels import CLIPPED, PASSED, PENDING, IntervalKernel
from shields.filters.cbf import CBFFilter

KERNELS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not compiled.AVAILABLE,
                                                                     reason="numba is not installed"))]


def filters(env_id, kernel="numpy", **kwargs):
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    space = env.action_space
    low, high = space.low.astype(float), space.high.astype(float)
    model = env.unwrapped.model
    return env, CBFFilter(model, low, high), BatchCBFFilter(CBFFilter(model, low, high), kernel=kernel)


def states_in_box(env, count, rng, spread=1.05):
    """States across the whole box (and a little beyond), not only the default reset."""
    half = np.array(env.unwrapped.params.half_widths)
    return rng.uniform(-spread * half, spread * half, size=(count, len(half)))


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("env_id", ["LinearExploration-v0", "LaneKeeping-v0"])
def test_the_kernel_gives_the_per_env_filters_actions_and_solvers(env_id, kernel):
    env, per_env, batch = filters(env_id, kernel)
    rng = np.random.default_rng(3)
    count = 512
    if env_id == "LaneKeeping-v0":
        states = rng.uniform(-1, 1, size=(count, 4)) * np.array([0.9, 1.0, 0.3, 0.5])
    else:
        states = states_in_box(env, count, rng)
    space = env.action_space
    actions = rng.uniform(space.low, space.high, size=(count, 1)).astype(np.float32)
    barriers = env.unwrapped.safety.barriers
    u, report = batch.certify_batch(states, actions, [barriers] * count)
    solvers = set()
    for e in range(count):
        expected, expected_report = per_env.certify(states[e], actions[e], SafetySpec(barriers, states[e]))
        np.testing.assert_allclose(u[e], expected, rtol=0, atol=1e-9)
        assert report["solver"][e] == expected_report["solver"]
        assert report["feasible"][e] == expected_report["feasible"]
        solvers.add(expected_report["solver"])
    assert {"none", "closed-form"} <= solvers  # both vectorized outcomes were compared


@pytest.mark.parametrize("kernel", KERNELS)
def test_an_edge_seeker_gets_the_per_env_answer_and_never_a_violated_row(kernel):
    """Float64 actions at the per-env filter's own pass threshold (found by bisection) and a few ulps either side:
    there the kernel's conservative test and the per-env test disagree, the near band is checked row by row, and
    what passes unchanged is exactly what the per-env filter passes."""
    env = gym.make("LinearExploration-v0")
    env.reset(seed=0)
    space = env.action_space
    low, high = space.low.astype(float), space.high.astype(float)
    model = env.unwrapped.model
    per_env = CBFFilter(model, low, high, action_dtype=np.float64)
    batch = BatchCBFFilter(CBFFilter(model, low, high, action_dtype=np.float64), kernel=kernel)
    barriers = env.unwrapped.safety.barriers
    states = states_in_box(env, 30, np.random.default_rng(5), spread=0.98)

    def passes(x, u):
        return per_env.certify(x, np.array([u]), SafetySpec(barriers, x))[1]["solver"] == "none"

    candidates = []
    for x in states:
        G, b = per_env.constraints(x, barriers)
        lo = max([bi / g for g, bi in zip(G[:, 0], b) if g > 0] + [-5.0])
        if lo <= -5.0 or lo >= 5.0 or not passes(x, min(lo + 1e-9, 5.0)):
            continue
        below, above = lo - 1e-9, lo + 1e-9  # fails, passes
        for _ in range(80):
            middle = 0.5 * (below + above)
            below, above = (below, middle) if passes(x, middle) else (middle, above)
        candidates += [(x, above + k * np.spacing(above)) for k in range(-4, 5)]
    assert len(candidates) >= 9 * 10  # thresholds inside the bounds were found
    X = np.array([c[0] for c in candidates])
    U = np.array([[c[1]] for c in candidates])
    u, report = batch.certify_batch(X, U, [barriers] * len(X))
    outcomes = set()
    for e, (x, nominal) in enumerate(candidates):
        expected, expected_report = per_env.certify(x, np.array([nominal]), SafetySpec(barriers, x))
        assert report["solver"][e] == expected_report["solver"]  # passed unchanged exactly when per-env passes
        np.testing.assert_allclose(u[e], expected, rtol=0, atol=1e-9)
        outcomes.add(expected_report["solver"])
        G, b = per_env.constraints(x, barriers)
        assert np.all(G @ u[e] - b >= 0.0)  # the executed action keeps every row
    assert outcomes == {"none", "closed-form"}  # both sides of the threshold were compared


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_zero_row_that_cannot_hold_is_left_to_the_per_env_filter(kernel):
    env, per_env, batch = filters("LinearExploration-v0", kernel)
    impossible = (AffineBarrier("far", c=np.array([0.0, 1.0]), d=-1e3),)  # h < 0, no input reaches it in a step
    count = 8
    states = np.zeros((count, 2))
    actions = np.full((count, 1), 0.5, dtype=np.float32)
    u, report = batch.certify_batch(states, actions, [impossible] * count)
    expected, expected_report = per_env.certify(states[0], actions[0], SafetySpec(impossible, states[0]))
    assert not expected_report["feasible"] and not report["feasible"].any()
    np.testing.assert_array_equal(u, np.tile(expected, (count, 1)))


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_kernel_codes_cover_pass_clip_and_pending(kernel):
    env, _, batch = filters("LinearExploration-v0", kernel)
    barriers = env.unwrapped.safety.barriers
    stack = batch.filter.stacked(barriers)
    kernel = batch.kernel(stack)
    d = np.array([[b.d for b in barriers]] * 3)
    states = np.array([[0.0, 0.0], [0.99, 0.0], [50.0, 50.0]])  # inside, at the edge, far outside
    result = batch.kernel(stack).certify(states, np.array([0.0, 5.0, 0.0]), d, d)
    assert result.code.tolist() == [PASSED, CLIPPED, PENDING]


def random_batch(stack, barriers, count, rng, dtype=np.float32, low=-5.0, high=5.0):
    """States across and beyond the box, actions in the bounds (values of ``dtype``), offsets per sub-env."""
    states = rng.uniform(-1.3, 1.3, size=(count, stack.K.shape[1]))
    u = rng.uniform(low, high, size=count).astype(dtype).astype(np.float64)
    d = np.array([[b.d for b in barriers]] * count) + rng.normal(0.0, 0.05, size=(count, len(barriers)))
    d_next = d + rng.normal(0.0, 0.01, size=d.shape)
    return states, u, d, d_next


@pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("env_id", ["LinearExploration-v0", "LaneKeeping-v0"])
def test_the_compiled_kernel_makes_the_numpy_kernels_decisions(env_id, dtype):
    """Same codes, the executed actions to 1e-9 (the numpy kernel's rows are a matrix product, a last bit off),
    on offsets per sub-env, on the native envs' stride-0 offsets, and on NaN states (left pending by both)."""
    env, per_env, _ = filters(env_id)
    barriers = env.unwrapped.safety.barriers
    stack = per_env.stacked(barriers)
    space = env.action_space
    arguments = (stack, float(space.low[0]), float(space.high[0]), per_env._ulp, dtype)
    numpy_kernel, compiled_kernel = IntervalKernel(*arguments), compiled.CompiledIntervalKernel(*arguments)
    rng = np.random.default_rng(21)
    states, u, d, d_next = random_batch(stack, barriers, 4096, rng, dtype, space.low[0], space.high[0])
    states[::97] = np.nan
    static = np.broadcast_to(d[0], d.shape)
    for offsets in ((d, d_next), (static, static)):
        expected = numpy_kernel.certify(states, u, *offsets)
        got = compiled_kernel.certify(states, u, *offsets)
        np.testing.assert_array_equal(got.code, expected.code)
        settled = got.code != PENDING
        np.testing.assert_allclose(got.executed[settled], expected.executed[settled], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.min_residual[settled], expected.min_residual[settled], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(got.rounded, got.executed.astype(dtype))
        np.testing.assert_array_equal(got.correction[settled], np.abs(got.executed - u)[settled])
        np.testing.assert_array_equal(np.sort(got.clipped), np.flatnonzero(got.code == CLIPPED))
        np.testing.assert_array_equal(np.sort(got.pending), np.flatnonzero(got.code == PENDING))
        assert set(got.code[np.isnan(states[:, 0])].tolist()) == {PENDING}  # a NaN row never passes
        assert {PASSED, CLIPPED} <= set(got.code.tolist())


@pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
def test_the_compiled_kernels_rows_are_the_per_env_filters_bit_for_bit():
    """Its ``B`` is accumulated as :meth:`shields.core.rows.CBFRows.offsets` does, so each executed action's smallest
    residual is the per-env rows' exactly."""
    from shields.core.rows import CBFRows

    env, per_env, _ = filters("LaneKeeping-v0")
    barriers = env.unwrapped.safety.barriers
    stack = per_env.stacked(barriers)
    kernel = compiled.CompiledIntervalKernel(stack, -5.0, 5.0, per_env._ulp, np.float32)
    states, u, d, d_next = random_batch(stack, barriers, 1000, np.random.default_rng(4))
    result = kernel.certify(states, u, d, d_next)
    rows = CBFRows.offsets(stack, states, d, d_next)
    np.testing.assert_array_equal(result.min_residual, np.min(result.executed[:, None] * stack.a[:, 0] - rows, axis=1))


def test_a_kernel_choice_that_is_not_offered_is_refused():
    env, per_env, _ = filters("LinearExploration-v0")
    with pytest.raises(ValueError, match="kernel='fortran'"):
        BatchCBFFilter(per_env, kernel="fortran")
    if not compiled.AVAILABLE:
        with pytest.raises(ImportError, match="fast"):
            BatchCBFFilter(per_env, kernel="numba")


def test_the_torch_kernel_equals_the_numpy_kernel():
    torch = pytest.importorskip("torch")
    from shields.core.batch_kernels import TorchIntervalKernel

    for env_id in ("LinearExploration-v0", "LaneKeeping-v0"):
        env, _, batch = filters(env_id, "numpy")
        barriers = env.unwrapped.safety.barriers
        stack = batch.filter.stacked(barriers)
        numpy_kernel = batch.kernel(stack)
        torch_kernel = TorchIntervalKernel(stack, batch.low[0], batch.high[0], batch.filter._ulp, np.float32)
        rng = np.random.default_rng(11)
        count = 2048
        states = rng.uniform(-1.2, 1.2, size=(count, stack.K.shape[1]))
        space = env.action_space
        u = rng.uniform(space.low, space.high, size=count).astype(np.float32).astype(np.float64)
        d = np.array([[b.d for b in barriers]] * count)
        expected = numpy_kernel.certify(states, u, d, d)
        got = torch_kernel.certify(*(torch.as_tensor(a) for a in (states, u, d, d)))
        np.testing.assert_allclose(got.executed.numpy(), expected.executed, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(got.code.numpy(), expected.code)
        assert {PASSED, CLIPPED} <= set(expected.code.tolist())


def test_vector_shield_reads_the_native_env_as_arrays_and_matches_the_sync_path():
    count, steps = 32, 60
    native = VectorCBFShield(gym.make_vec("LinearExploration-v0", num_envs=count,
                                          vectorization_mode="vector_entry_point"))
    sync = VectorCBFShield(gym.make_vec("LinearExploration-v0", num_envs=count, vectorization_mode="sync"))
    assert native._native is not None and sync._native is None
    bare = gym.make_vec("LinearExploration-v0", num_envs=count, vectorization_mode="vector_entry_point")
    violations = {"native": 0, "sync": 0, "bare": 0}
    for env in (native, sync, bare):
        env.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(steps):
        actions = np.where(rng.random((count, 1)) < 0.5, -5.0, 5.0).astype(np.float32)  # bang-bang
        results = {name: env.step(actions) for name, env in (("native", native), ("sync", sync), ("bare", bare))}
        np.testing.assert_array_equal(results["native"][0], results["sync"][0])
        for key in ("u_safe", "feasible", "certified", "solver"):
            np.testing.assert_array_equal(results["native"][4]["shield"][key], results["sync"][4]["shield"][key])
        for name, result in results.items():
            violations[name] += int(np.sum(result[4]["violation"]))
    # 32 sub-envs x 60 steps each
    assert violations["native"] == violations["sync"] == 0 and violations["bare"] > 0, violations


def test_torch_filter_equals_the_numpy_batched_shield_including_its_fallbacks():
    torch = pytest.importorskip("torch")
    from shields import TorchCBFFilter

    env, _, batch = filters("LaneKeeping-v0")
    shield = TorchCBFFilter.from_env(env, device="cpu")
    barriers = env.unwrapped.safety.barriers
    rng = np.random.default_rng(4)
    count = 1024
    states = rng.uniform(-1, 1, size=(count, 4)) * np.array([1.3, 1.0, 0.3, 0.5])  # some beyond the lane
    actions = rng.uniform(-0.1, 0.1, size=(count, 1)).astype(np.float32)
    expected, expected_report = batch.certify_batch(states, actions, [barriers] * count)
    u, report = shield.certify(torch.as_tensor(states), torch.as_tensor(actions))
    assert isinstance(u, torch.Tensor) and u.shape == (count, 1)
    np.testing.assert_allclose(u.numpy(), expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(report["feasible"].numpy(), expected_report["feasible"])
    assert report["solver"] == expected_report["solver"].tolist()
    assert {"none", "closed-form"} <= set(report["solver"]) and not report["feasible"].all()  # fallbacks compared
    offsets = np.tile([b.d for b in barriers], (count, 1)) + 0.05  # each sub-env its own (static) offsets
    moved = [tuple(dataclasses.replace(b, d=d) for b, d in zip(barriers, row)) for row in offsets]
    expected, _ = batch.certify_batch(states, actions, moved)
    u, _ = shield.certify(torch.as_tensor(states), torch.as_tensor(actions), offsets=torch.as_tensor(offsets))
    np.testing.assert_allclose(u.numpy(), expected, rtol=0, atol=1e-6)


def test_torch_filter_rejects_bad_input():
    torch = pytest.importorskip("torch")
    from shields import TorchCBFFilter

    shield = TorchCBFFilter.from_env(gym.make("LinearExploration-v0"))
    with pytest.raises(ValueError, match="actions must be finite"):
        shield.certify(torch.zeros(2, 2), torch.tensor([[np.nan], [0.0]]))
    with pytest.raises(ValueError, match="states must have shape"):
        shield.certify(torch.zeros(3, 2), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="offsets must have shape"):
        shield.certify(torch.zeros(2, 2), torch.zeros(2, 1), offsets=torch.zeros(2, 1))
    with pytest.raises(ValueError, match="one input only"):
        TorchCBFFilter.from_env(gym.make("MultiRobotSwap-v0"))


def test_two_input_projection_equals_daqp_and_the_per_env_filter():
    """The batched active-set projection: exactly DAQP's solution on random solvable 2-input QPs (none missed, none
    claimed where DAQP finds no solution), and through BatchCBFFilter the per-env filter's actions on a 2-input
    plant from states across the box."""
    from shields.core.projection import project_two_inputs
    from shields.core.qp import ProjectionQP

    rng = np.random.default_rng(0)
    count, rows = 400, 5
    G = rng.normal(size=(count, rows, 2))
    b = rng.normal(size=(count, rows)) * 0.5 - 0.3
    u_nom = rng.uniform(-1, 1, size=(count, 2))
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    u, solved = project_two_inputs(u_nom, G, b, low, high)
    qp = ProjectionQP(low, high, solver="daqp")
    for q in range(count):
        expected, status = qp.solve(u_nom[q], G[q], b[q])
        exact = status.feasible and "slack" not in status.solver
        assert solved[q] == exact
        if exact:
            np.testing.assert_allclose(u[q], expected, rtol=0, atol=1e-7)
    assert 0 < solved.sum() < count  # both outcomes compared


@pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
def test_the_compiled_projection_is_the_numpy_one():
    """:func:`shields.core.projection.project_two_inputs` on either kernel: the same ``solved`` and the same solutions,
    on random problems with padding rows, per-problem bounds, parallel rows and nominals already feasible."""
    from shields.core.projection import project_two_inputs

    rng = np.random.default_rng(12)
    count, rows = 3000, 6
    G = rng.normal(size=(count, rows, 2))
    G[:, -1] = 0.0  # a padding row
    G[::7, 1] = 2.0 * G[::7, 0]  # parallel rows
    b = rng.normal(size=(count, rows)) * 0.5 - 0.3
    b[:, -1] = -1.0
    u_nom = rng.uniform(-1.5, 1.5, size=(count, 2))
    low = -rng.uniform(0.5, 1.5, size=(count, 2))
    high = rng.uniform(0.5, 1.5, size=(count, 2))
    expected, expected_solved = project_two_inputs(u_nom, G, b, low, high, kernel="numpy")
    got, solved = project_two_inputs(u_nom, G, b, low, high, kernel="numba")
    np.testing.assert_array_equal(solved, expected_solved)
    np.testing.assert_allclose(got[solved], expected[solved], rtol=0, atol=1e-12)
    assert 0 < solved.sum() < count and np.any(np.all(got == u_nom, axis=1))  # every outcome compared


TWO_INPUTS = dict(A=((0.0, 1.0), (1.0, 2.0)), B=((1.0, 0.3), (1.5, -1.0)))


@pytest.mark.parametrize("kernel", KERNELS)
def test_two_inputs_through_the_batch_give_the_per_env_filters_actions(kernel):
    """Through BatchCBFFilter, the per-env filter's actions on a 2-input plant from states across the box."""
    rng = np.random.default_rng(0)
    env, per_env, batch = filters("LinearExploration-v0", kernel, **TWO_INPUTS)
    space = env.action_space
    barriers = env.unwrapped.safety.barriers
    states = states_in_box(env, 300, rng)
    actions = rng.uniform(space.low, space.high, size=(300, 2)).astype(np.float32)
    got, report = batch.certify_batch(states, actions, [barriers] * 300)
    for e in range(300):
        expected, expected_report = per_env.certify(states[e], actions[e], SafetySpec(barriers, states[e]))
        np.testing.assert_allclose(got[e], expected, rtol=0, atol=1e-6)
        assert report["feasible"][e] == expected_report["feasible"]
    assert "active-set" in set(report["solver"]) and "none" in set(report["solver"])


@pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_compiled_two_input_path_makes_the_numpy_paths_decisions(dtype):
    """The same solver names and, to 1e-9, the same actions and residuals as the numpy path, on offsets per sub-env
    that make some rows conflict (left to the per-env filter's slack QP by both), with NaN states among them."""
    env = gym.make("LinearExploration-v0", **TWO_INPUTS)
    env.reset(seed=0)
    space = env.action_space
    low, high = space.low.astype(float), space.high.astype(float)
    model = env.unwrapped.model
    barriers = env.unwrapped.safety.barriers
    rng = np.random.default_rng(8)
    count = 3000
    states = states_in_box(env, count, rng, spread=1.2)
    states[::101] = np.nan
    actions = rng.uniform(low, high, size=(count, 2)).astype(dtype)
    d = np.array([[b.d for b in barriers]] * count) + rng.normal(0.0, 0.3, size=(count, len(barriers)))
    sets = [tuple(dataclasses.replace(b, d=float(offset)) for b, offset in zip(barriers, row)) for row in d]
    reports = {}
    for kernel in ("numpy", "numba"):
        batch = BatchCBFFilter(CBFFilter(model, low, high, action_dtype=dtype), kernel=kernel)
        stack = batch.filter.stacked(barriers)
        with np.errstate(invalid="ignore"):
            reports[kernel] = batch.certify_affine(states, actions, stack, d, d, barrier_sets=sets)
    (u_numpy, numpy_report), (u_numba, numba_report) = reports["numpy"], reports["numba"]
    assert u_numba.dtype == u_numpy.dtype == dtype
    np.testing.assert_array_equal(numba_report["solver"], numpy_report["solver"])
    np.testing.assert_allclose(u_numba, u_numpy, rtol=0, atol=1e-9)
    for key in ("feasible", "intervened"):
        np.testing.assert_array_equal(numba_report[key], numpy_report[key])
    np.testing.assert_allclose(numba_report["correction"], numpy_report["correction"], rtol=0, atol=1e-9)
    settled = np.isfinite(states[:, 0])
    np.testing.assert_allclose(numba_report["min_residual"][settled], numpy_report["min_residual"][settled],
                               rtol=1e-9, atol=1e-9)
    assert {"none", "active-set"} <= set(numba_report["solver"])
    assert "slack" in set(numba_report["solver"])  # conflicting rows went to the per-env filter's slack QP


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("env_id, inputs", [("LinearExploration-v0", 1), ("LaneKeeping-v0", 1),
                                            ("LinearExploration-v0", 2)])
def test_the_battery_across_a_native_batch_from_the_whole_certified_set(env_id, inputs, kernel):
    """The stress battery's open-loop agents, one per sub-env, and a batched edge seeker (bisection on what the
    batch passes unchanged), from starts drawn across the whole certified set, 120 steps: 0 violations and 0
    infeasible steps under VectorCBFShield on the native env; the same open-loop agents bare violate. Two inputs:
    the box plant with ``B = ((1, 0.3), (0.2, 1))``, its corrections by the batched active-set QP."""
    from safeshield.stress import OPEN_LOOP_AGENTS, open_loop

    kwargs: dict = {"terminate_on_violation": False} if env_id == "LaneKeeping-v0" else {}
    if inputs == 2:
        kwargs["B"] = ((1.0, 0.3), (0.2, 1.0))
    single = gym.make(env_id, **kwargs)
    single.reset(seed=0)
    open_agents = list(OPEN_LOOP_AGENTS)
    per_agent = 6
    count = per_agent * (len(open_agents) + 1)  # the last block: edge seekers
    shielded = VectorCBFShield(gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point",
                                            **kwargs), kernel=kernel)
    bare = gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point", **kwargs)
    certificate = shielded.certificate
    assert certificate.certified
    rng = np.random.default_rng(7)
    n = single.unwrapped.model.state_dim
    box = np.array(single.unwrapped.params.half_widths if env_id != "LaneKeeping-v0" else [0.45, 2.0, 1.0, 2.0])
    starts = []
    while len(starts) < count:  # uniform over the certified set, by rejection from a box around it
        x = rng.uniform(-box, box, size=n)
        if certificate.contains(x):
            starts.append(x)
    starts = np.array(starts)
    policies = [open_loop(single, name, np.random.default_rng(k)) for name in open_agents
                for k in range(per_agent)]
    space = single.action_space
    low, high = space.low.astype(float), space.high.astype(float)
    counts, solvers = {}, set()
    for name, env in (("shielded", shielded), ("bare", bare)):
        env.reset(seed=0)
        env.unwrapped.states[:] = starts
        violations = infeasible = 0
        direction = np.sign(np.random.default_rng(3).uniform(-1, 1, size=(per_agent, 1)))
        for step in range(120):
            actions = np.array([policy(step, single) for policy in policies] + [np.zeros(inputs)] * per_agent)
            if name == "shielded":  # the edge seekers: the furthest action along their direction still passed
                core, stack = shielded._native.core, shielded._native.stack
                states, offsets = core.states.copy(), core.barrier_offsets
                inside, outside = np.zeros((per_agent, 1)), np.ones((per_agent, 1))
                for _ in range(30):
                    middle = (inside + outside) / 2
                    trial = actions.copy()
                    trial[-per_agent:] = (low + high) / 2 + middle * direction * (high - low) / 2
                    _, report = shielded.batch.certify_batch(states, trial.astype(np.float32),
                                                             [core.barriers] * len(states),
                                                             arrays=(stack, offsets, offsets))
                    passed = (report["solver"][-per_agent:] == "none")[:, None]
                    inside, outside = np.where(passed, middle, inside), np.where(passed, outside, middle)
                actions[-per_agent:] = (low + high) / 2 + inside * direction * (high - low) / 2
            _, _, terminated, truncated, info = env.step(actions.astype(np.float32))
            violations += int(np.sum(info["violation"]))
            if name == "shielded":
                infeasible += int(np.sum(~info["shield"]["feasible"]))
                solvers.update(info["shield"]["solver"])
        counts[name] = (violations, infeasible)
    # count sub-envs x 120 steps each way
    assert counts["shielded"] == (0, 0) and counts["bare"][0] > 0, counts
    assert ("active-set" if inputs == 2 else "closed-form") in solvers  # the batched correction was exercised


@pytest.mark.parametrize("scenario", [1, 3])
def test_the_battery_across_a_native_urban_batch(scenario):
    """The battery's open-loop agents (uniform, bang-bang, constant pushes), six sub-envs each, on the urban
    crossing's native vector env: under VectorCBFShield (moving barriers read by layout) no sub-env crashes and
    every step is feasible; the same agents on the bare batch crash."""
    from safeshield.stress import OPEN_LOOP_AGENTS, open_loop

    single = gym.make("UrbanCrossing-v0", scenario=scenario)
    single.reset(seed=0)
    open_agents = list(OPEN_LOOP_AGENTS)
    per_agent = 6
    count = per_agent * len(open_agents)
    counts = {}
    for name in ("shielded", "bare"):
        env = gym.make_vec("UrbanCrossing-v0", num_envs=count, vectorization_mode="vector_entry_point",
                           scenario=scenario)
        if name == "shielded":
            env = VectorCBFShield(env)
        policies = [open_loop(single, agent, np.random.default_rng(k)) for agent in open_agents
                    for k in range(per_agent)]
        env.reset(seed=0)
        violations = infeasible = 0
        for step in range(150):
            actions = np.array([policy(step, single) for policy in policies], dtype=np.float32)
            _, _, _, _, info = env.step(actions)
            violations += int(np.sum(info["violation"]))
            if name == "shielded":
                infeasible += int(np.sum(~info["shield"]["feasible"]))
        counts[name] = (violations, infeasible)
    # 32 sub-envs x 60 steps each way
    assert counts["shielded"] == (0, 0) and counts["bare"][0] > 0, counts


@pytest.mark.slow
def test_the_battery_and_edge_seekers_across_a_native_swap_batch():
    """The battery's open-loop agents (2 sub-envs each) and edge seekers (4 sub-envs: the largest action along a
    random direction that the batched check still passes unchanged, by bisection) on MultiRobotSwap-v0's native
    vector env, every robot pushed toward the centre: under VectorCBFShield no pair comes within D_s and every step
    is feasible; the same actions on the bare batch collide."""
    from safeshield.stress import OPEN_LOOP_AGENTS, open_loop

    single = gym.make("MultiRobotSwap-v0")
    single.reset(seed=0)
    open_agents = list(OPEN_LOOP_AGENTS)
    per_agent, seekers = 2, 4
    count = per_agent * len(open_agents) + seekers
    policies = [open_loop(single, agent, np.random.default_rng(k)) for agent in open_agents for k in range(per_agent)]
    start = single.unwrapped.start.reshape(-1)
    directions = np.random.default_rng(5).normal(size=(seekers, start.size))
    counts = {}
    for name in ("shielded", "bare"):
        env = gym.make_vec("MultiRobotSwap-v0", num_envs=count, vectorization_mode="vector_entry_point")
        shielded = VectorCBFShield(env) if name == "shielded" else None
        run = shielded if shielded is not None else env
        run.reset(seed=0)
        violations = infeasible = 0
        for step in range(60):
            states = env.unwrapped.states
            inward = np.clip(-2.0 * states, -1.0, 1.0)  # every robot toward the centre: they meet there
            actions = np.clip(inward + 0.5 * np.array([policy(step, single) for policy in policies]
                                                      + [np.zeros(start.size)] * seekers), -1.0, 1.0)
            if shielded is not None:  # the edge seekers: the furthest scale along their direction still passed
                inside, outside = np.zeros((seekers, 1)), np.ones((seekers, 1))
                for _ in range(20):
                    middle = (inside + outside) / 2
                    trial = actions.copy()
                    trial[-seekers:] = np.clip(inward[-seekers:] + middle * directions, -1.0, 1.0)
                    _, report = shielded.batch.certify_distances(states.copy(), trial.astype(np.float32),
                                                                 env.unwrapped.barriers,
                                                                 [env.unwrapped.barriers] * count)
                    passed = (report["solver"][-seekers:] == "none")[:, None]
                    inside, outside = np.where(passed, middle, inside), np.where(passed, outside, middle)
                actions[-seekers:] = np.clip(inward[-seekers:] + inside * directions, -1.0, 1.0)
            _, _, _, _, info = run.step(actions.astype(np.float32))
            violations += int(np.sum(info["violation"]))
            if shielded is not None:
                infeasible += int(np.sum(~info["shield"]["feasible"]))
        counts[name] = (violations, infeasible)
    # 32 sub-envs x 60 steps each way
    assert counts["shielded"] == (0, 0) and counts["bare"][0] > 0, counts


@pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("env_id, kwargs", [("LaneKeeping-v0", {}), ("LinearExploration-v0", {"B": ((1.0, 0.3),
                                                                                                   (0.2, 1.0))})])
def test_the_vector_shield_steps_the_same_on_either_kernel(env_id, kwargs):
    """64 native sub-envs, 60 steps of random actions through ``VectorCBFShield(kernel=...)``: the same solver
    names at every step and the same trajectories (to 1e-9), with corrections along the way."""
    runs = {}
    for kernel in ("numpy", "numba"):
        env = VectorCBFShield(gym.make_vec(env_id, num_envs=64, vectorization_mode="vector_entry_point", **kwargs),
                              kernel=kernel)
        obs, _ = env.reset(seed=5)
        rng = np.random.default_rng(5)
        trajectory, names = [obs], []
        for _ in range(60):
            obs, _, _, _, info = env.step(rng.uniform(env.single_action_space.low, env.single_action_space.high,
                                                      size=(64,) + env.single_action_space.shape).astype(np.float32))
            trajectory.append(obs)
            names.append(info["shield"]["solver"])
        runs[kernel] = np.array(trajectory), np.array(names)
    np.testing.assert_array_equal(runs["numba"][1], runs["numpy"][1])
    np.testing.assert_allclose(runs["numba"][0], runs["numpy"][0], rtol=0, atol=1e-9)
    assert set(runs["numba"][1].ravel()) - {"none", "reset"}  # some steps were corrected


@pytest.mark.parametrize("scenario", [1, 3])
def test_the_urban_certified_flag_is_read_from_the_layouts_as_each_sub_envs_spec_gives_it(scenario):
    """The viable sets' certified flag from ``barrier_groups()`` arrays equals :meth:`Certificate.holds_batch` on
    the sub-envs' own specs, step by step, with states both in and out of the sets (drives into the traffic)."""
    count = 48
    env = VectorCBFShield(gym.make_vec("UrbanCrossing-v0", num_envs=count, vectorization_mode="vector_entry_point",
                                       scenario=scenario))
    bare = gym.make_vec("UrbanCrossing-v0", num_envs=count, vectorization_mode="vector_entry_point",
                        scenario=scenario)
    certificate = env.certificate
    assert certificate.moving_sets is not None and certificate.certified
    seen = set()
    for source in (env, bare):  # the shield's states stay in the sets; the bare ones leave them
        source.reset(seed=1)
        core = source.unwrapped
        rng = np.random.default_rng(1)
        space = source.single_action_space
        for _ in range(80):
            source.step(rng.uniform(0.0, space.high, size=(count,) + space.shape).astype(np.float32))
            expected = certificate.holds_batch(core.states, core.get_attr("safety"))
            got = certificate.holds_groups(core.states, core.barrier_groups())
            np.testing.assert_array_equal(got, expected)
            seen.update(expected.tolist())
    assert seen == {True, False}  # both answers were compared
