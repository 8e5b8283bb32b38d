"""Section 10: the certificates' cost at construction, against one HiGHS LP."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section


def bench_certify(rows, repeats):
    """The certificate's cost at construction (its cache cleared before each call) against one HiGHS LP of the
    lane's size (4 variables, 8 rows)."""
    from scipy.optimize import linprog

    import shields.certificate as certificate
    from shields import certify as certify_env

    rng = np.random.default_rng(0)
    A, b, c = rng.normal(size=(8, 4)), np.ones(8), rng.normal(size=4)

    def one_lp():
        linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * 4, method="highs")

    cases = (("LinearExploration-v0", {}), ("LaneKeeping-v0", {}), ("LaneKeeping-v0", {"dt": 0.2}))
    for env_id, kwargs in cases:
        env = gym.make(env_id, **kwargs)

        def certify(env=env):
            certificate.clear_cache()
            certify_env(env)

        result = compare_timings(certify, one_lp, repeats, 1)
        label = env_id + "".join(f" {k}={v}" for k, v in kwargs.items())
        rows.append(Row("10 certificate", label, f"certify ({certify_env(env).method})", "one HiGHS LP",
                        *result, repeats))

    env = gym.make("LinearExploration-v0")
    base, prior = env.unwrapped, env.unwrapped.model_prior

    def robust():
        certificate.clear_cache()
        certificate.certify_robust(prior.A, prior.B, prior.bound, base.dt, base.barriers, env.action_space.low,
                                   env.action_space.high)

    rows.append(Row("10 certificate", "LinearExploration-v0, AR-CBF over the prior's box",
                    "certify_robust (vertices+lp)", "one HiGHS LP", *compare_timings(robust, one_lp, repeats, 1),
                    repeats))

    from shields.certificate.robust_subset import robust_invariant_subset

    narrow = (base.model.A + 0.005, base.model.B + 0.005, 0.1)
    for label, (A0, B0, bound) in (("Table 3.1's prior: no subset exists", (prior.A, prior.B, prior.bound)),
                                   ("a guess 0.005 off, prior_bound 0.1: a subset", narrow)):
        def subset(A0=A0, B0=B0, bound=bound):
            certificate.clear_cache()
            return robust_invariant_subset(A0, B0, bound, base.dt, base.barriers, env.action_space.low,
                                           env.action_space.high)

        rows.append(Row("10 certificate", f"LinearExploration-v0, AR-CBF subset ({label})",
                        f"robust_invariant_subset (certified: {subset().certified})", "one HiGHS LP",
                        *compare_timings(subset, one_lp, max(3, repeats // 3), 1), max(3, repeats // 3)))


@section("certify", "the certificates' cost at construction", number=10)
def run(rows: list, settings: Settings) -> None:
    bench_certify(rows, 3 if settings.quick else 7)
