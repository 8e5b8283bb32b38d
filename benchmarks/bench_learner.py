"""Section 5: the chapter 2 learner's iteration."""

from __future__ import annotations

import gymnasium as gym

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section


def bench_learner(rows, repeats):
    from agents.safe_off_policy import SafeBehaviour, SafeOffPolicyRL

    cases = (("LinearExploration-v0", {}, 1.0),
             ("LaneKeeping-v0", {"disturbance_schedule": ((0.0, 0.0),)}, (0.95, 2.0)))
    for env_id, kwargs, gamma in cases:
        env = gym.make(env_id, dt=0.005, terminate_on_violation=False, max_episode_steps=1000, **kwargs)
        behaviour = SafeBehaviour.lane_keeping(env) if env_id.startswith("Lane") else SafeBehaviour(env, noise=1.0)
        behaviour.K = 0.5 * behaviour.K
        learner = SafeOffPolicyRL(env, gamma=gamma)
        data = learner.collect(behaviour, intervals=400, seed=0, episode_intervals=100)
        n = env.observation_space.shape[0]

        def fit(gamma=gamma):
            SafeOffPolicyRL(env, gamma=gamma, initial_actor=-behaviour.K).fit(data)

        collect = lambda: learner.collect(behaviour, intervals=400, seed=0, episode_intervals=100)  # noqa: E731
        result = compare_timings(fit, collect, max(2, repeats // 2), 1)
        iterations = SafeOffPolicyRL(env, gamma=gamma, initial_actor=-behaviour.K).fit(data).iterations
        rows.append(Row("5 learner", f"Algorithm 1, {env_id} (n = {n}), 400 intervals, {iterations} iterations",
                        "fit (policy iteration)",
                        "collect the data (4000 shielded env steps)", *result, max(2, repeats // 2)))


@section("learner", "one iteration of the chapter 2 learner", number=5)
def run(rows: list, settings: Settings) -> None:
    bench_learner(rows, settings.repeats)
