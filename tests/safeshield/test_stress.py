"""``safeshield stress``: the battery passes on every registered env x applicable shield, and the same battery
breaks the bare env; the L-ZCBF hole it found stays closed; the command's exit codes and replay files."""

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safeshield.cli import main
from safeshield.stress import AGENTS, FAILURES_KEPT, StressConfig, StressError, replay, stress
from shields import LZCBFShield

FAST = tuple(agent for agent in AGENTS if agent not in ("edge",))
# (env id, kwargs, shield, max_steps): every registered env x every shield that applies to it; HighwayIntersection-v0
# x lzcbf (its battery takes about 90 s) is the slow test below.
CASES = [
    ("LaneKeeping-v0", {}, "cbf", None),
    ("LinearExploration-v0", {}, "cbf", None),
    ("LinearExploration-v0", {}, "arcbf", 100),
    ("UrbanCrossing-v0", {"scenario": 1}, "cbf", 300),  # the headways' viable sets (before: infeasible steps)
    ("UrbanCrossing-v0", {"scenario": 3}, "cbf", 150),
    ("UrbanCrossing-v0", {"scenario": 1}, "lzcbf", 300),  # the agents' viable sets (before: infeasible steps)
    ("UrbanCrossing-v0", {"scenario": 3}, "lzcbf", 150),
    ("MultiRobotSwap-v0", {}, "cbf", 150),
    # the info-gap shield guarantees h >= 0 only for errors within its horizon: with exact measurements every
    # violation would be its own; with §5.4's errors the battery counts those beyond the horizon apart (below)
    ("MultiRobotSwap-v0", {"measurement_errors": (0.0,) * 5}, "infogap", 150),
    ("MultiRobotSwap-v0", {}, "infogap", 150),
]
CASE_IDS = [f"{env_id}-{shield}" + (f"-scenario={kwargs['scenario']}" if "scenario" in kwargs else "")
            for env_id, kwargs, shield, _ in CASES]
SLOW_CASES = {"LinearExploration-v0-arcbf", "UrbanCrossing-v0-lzcbf-scenario=1", "UrbanCrossing-v0-lzcbf-scenario=3",
              "MultiRobotSwap-v0-cbf", "MultiRobotSwap-v0-infogap"}
"""The cases of more than 3 s each, in the slow tier; each of these shields keeps its own invariance test in the
default tier (tests/shields/)."""


@pytest.mark.parametrize("env_id, kwargs, shield, max_steps", [
    pytest.param(*case, id=name, marks=[pytest.mark.slow] if name in SLOW_CASES else [])
    for case, name in zip(CASES, CASE_IDS)])
def test_the_battery_passes_under_the_shield_and_breaks_the_bare_env(env_id, kwargs, shield, max_steps):
    budget = 2 if env_id == "MultiRobotSwap-v0" else 1  # the search needs a few candidates to bring robots together
    shielded = stress(StressConfig(env_id, shield=shield, budget=budget, env_kwargs=kwargs, max_steps=max_steps))
    bare = stress(StressConfig(env_id, shield="none", budget=budget, env_kwargs=kwargs, max_steps=max_steps,
                               agents=FAST))
    assert shielded.passed, shielded.table()
    assert not bare.passed, bare.table()
    assert sum(result.violating_steps for result in bare.results) > 0
    assert sum(result.episodes for result in shielded.results) >= len(AGENTS) - 1 + 4  # every agent ran


@pytest.mark.slow
def test_the_battery_passes_on_the_highway_under_lzcbf_and_breaks_it_bare():
    """Before the lead barrier assumed the others' speed bound: 0 violating steps but 13 infeasible ones (a go-first
    commitment the shield could not keep when the vehicle behind sped up), so the battery exited 1."""
    shielded = stress(StressConfig("HighwayIntersection-v0", shield="lzcbf", budget=1))
    bare = stress(StressConfig("HighwayIntersection-v0", shield="none", budget=1, agents=FAST))
    assert shielded.passed, shielded.table()
    assert not bare.passed and sum(result.violating_steps for result in bare.results) > 0


def test_full_throttle_behind_scenario_3s_agent_no_longer_crashes():
    """The hole the battery found: the guard row's margin lagged a growing over-prediction by one step."""
    env = LZCBFShield(gym.make("UrbanCrossing-v0", scenario=3))
    worst = np.inf
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(400):
            _, _, terminated, truncated, info = env.step(np.array([4.0], dtype=np.float32))
            worst = min(worst, float(np.min(info["h"])))
            assert info["shield"]["feasible"]
            if terminated or truncated:
                break
    assert worst >= 0.0


def test_exit_codes_and_replay_files(tmp_path, capsys):
    args = ["stress", "--env", "LinearExploration-v0", "--budget", "1", "--max-steps", "30", "--agents",
            "uniform,bang-bang/1,search"]
    assert main(args + ["--shield", "cbf", "--out", str(tmp_path)]) == 0
    assert main(args + ["--shield", "none"]) == 1
    assert "FAILED" in capsys.readouterr().out
    assert main(["stress", "--env", "LinearExploration-v0", "--shield", "lzcbf"]) == 2  # does not apply
    assert main(args + ["--agents", "psychic"]) == 2
    record = tmp_path / "worst_search.json"
    assert replay(record) == pytest.approx(json.loads(record.read_text())["min_h"], abs=0.0)
    assert replay(record, shield="none") < 0  # the same actions, unshielded, leave the box


def test_failing_episodes_are_kept_as_replay_files_and_an_agents_seeds_do_not_depend_on_the_others(tmp_path):
    config = StressConfig("LinearExploration-v0", shield="none", budget=5, max_steps=40,
                          agents=("uniform", "bang-bang/1"), out=str(tmp_path))
    report = stress(config)
    alone = stress(replace(config, agents=("bang-bang/1",), out=None))
    both, single = report.results[1], alone.results[0]
    assert (single.violating_steps, single.worst_min_h) == (both.violating_steps, both.worst_min_h)
    assert [f["seed"] for f in single.failures] == [f["seed"] for f in both.failures]
    assert 0 < len(both.failures) <= FAILURES_KEPT  # every bare bang-bang episode leaves the box; 3 are kept
    for failure in both.failures:
        path = tmp_path / f"failing_bang-bang_1_{failure['seed']}.json"
        assert path in report.replay_files and failure["violations"] > 0
        assert replay(path) == pytest.approx(failure["min_h"], abs=0.0) and failure["min_h"] < 0
        assert replay(path, shield="cbf") >= 0  # the same actions through the shield stay in the box


def test_bad_configurations_are_typed_errors():
    with pytest.raises(StressError, match="budget"):
        StressConfig("LinearExploration-v0", budget=0)
    with pytest.raises(StressError, match="does not filter actions"):
        StressConfig("LinearExploration-v0", shield="barrier-cost")
    with pytest.raises(StressError, match="unknown shield"):
        StressConfig("LinearExploration-v0", shield="magic")
    with pytest.raises(StressError, match="cannot make"):
        stress(StressConfig("Nope-v0", max_steps=5))


def test_shield_kwargs_reach_the_shield_and_bad_ones_are_usage_errors(capsys):
    from safeshield.cli import main

    config = StressConfig("LaneKeeping-v0", shield="cbf", budget=1, max_steps=5, agents=("uniform",),
                          shield_kwargs={"keep": "barriers"})
    with pytest.warns(UserWarning, match="not proven feasible"):
        report = stress(config)
    assert report.starts == "the env's resets and its safe set"  # the barrier rows have no certified set
    assert stress(StressConfig("LaneKeeping-v0", budget=1, max_steps=5, agents=("uniform",))).starts == \
        "the env's resets and its certified set"
    assert main(["stress", "--env", "LaneKeeping-v0", "--shield-kwarg", "keep=nonsense", "--budget", "1"]) == 2
    assert "keep must be one of" in capsys.readouterr().err


def test_violations_the_env_attributes_to_another_agent_are_counted_apart():
    """The battery's pass rests on the shield's own violations: a violation the env attributes to another agent
    (``info["violation_cause"] == "other"``) is reported in its own column, and one of the ego's still fails."""
    from safeshield import stress as battery

    def episode_with(cause):
        class Attributed(gym.Wrapper):
            def step(self, action):
                obs, reward, terminated, truncated, info = self.env.step(action)
                return obs, reward, terminated, truncated, {**info, "violation_cause": cause if info["violation"]
                                                            else None}

        env = Attributed(gym.make("LinearExploration-v0"))
        return battery._episode(env, lambda step, env: np.array([5.0], dtype=np.float32), 0, None, 200)

    others, own = episode_with("other"), episode_with("ego")
    assert own.violations > 0 and own.others == 0
    assert others.violations == 0 and others.others == own.violations
    result = battery.AgentResult("constant/1")
    battery._count(StressConfig("LinearExploration-v0", shield="none"), False)(result, others, 0, None)
    report = battery.StressReport(StressConfig("LinearExploration-v0", shield="none"), [result])
    assert report.passed and "others' violations" in report.table()


def test_infeasible_steps_certified_at_an_assumption_breach_are_counted_apart():
    """An infeasible step is reported in its own column when the env listed agents outside what the barriers assume
    (``info["assumption_breaches"]``) at the state the step was certified at, and the shield's ``certify`` there is
    feasible without them. It still fails when that state had no breach, when the breach is reported only after the
    step (it cannot explain it), when the agents within the assumptions conflict on their own, and when the listed
    agent is not one the shield constrains."""
    from types import SimpleNamespace

    from safe_envs.spec import SafetySpec
    from safeshield import stress as battery

    def episode_with(breach_at, conflict):  # breach_at(step): the breaches in the info *after* ``step``
        class FakeShield(gym.Wrapper):  # every other step infeasible, as ``conflict`` decides from the agents
            steps = 0

            @property
            def safety_spec(self):
                agents = tuple(SimpleNamespace(agent_id=name) for name in ("car 1", "car 2", "car 3"))
                return SafetySpec(barriers=(), state=np.zeros(2), agents=agents)

            def certify(self, state, action, spec):
                return action, {"feasible": not conflict({agent.agent_id for agent in spec.agents})}

            def reset(self, **kwargs):
                self.steps = 0
                obs, info = self.env.reset(**kwargs)
                return obs, {**info, "assumption_breaches": breach_at(-1)}

            def step(self, action):
                obs, reward, terminated, truncated, info = self.env.step(action)
                report = self.certify(None, action, self.safety_spec)[1] if self.steps % 2 == 0 else {"feasible": True}
                info = {**info, "shield": report, "assumption_breaches": breach_at(self.steps)}
                self.steps += 1
                return obs, reward, terminated, truncated, info

        env = FakeShield(gym.make("LinearExploration-v0"))
        return battery._episode(env, lambda step, env: np.zeros(1, dtype=np.float32), 0, None, 6)

    reversing = {"car 1": "vehicle 1 drives backwards"}
    needs_car_1 = lambda agents: "car 1" in agents  # noqa: E731 - the conflict needs the breaching agent's rows
    cars_2_and_3 = lambda agents: {"car 2", "car 3"} <= agents  # noqa: E731 - agents within the assumptions
    explained = episode_with(lambda step: reversing, needs_car_1)
    assert (explained.infeasible, explained.breach_infeasible) == (0, 3)
    for own in (episode_with(lambda step: {}, needs_car_1),
                episode_with(lambda step: reversing if step % 2 == 0 else {}, needs_car_1),  # after each infeasible
                episode_with(lambda step: reversing, cars_2_and_3),
                episode_with(lambda step: {"car 9": "vehicle 9 drives backwards"}, needs_car_1)):
        assert (own.infeasible, own.breach_infeasible) == (3, 0)
    config = StressConfig("LinearExploration-v0", shield="none")
    counted, failed = battery.AgentResult("constant/0"), battery.AgentResult("constant/0")
    battery._count(config, False)(counted, explained, 0, None)
    battery._count(config, False)(failed, own, 0, None)
    assert battery.StressReport(config, [counted]).passed
    assert "infeasible at others' breaches" in battery.StressReport(config, [counted]).table()
    assert not battery.StressReport(config, [failed]).passed


def test_info_gap_violations_are_excused_only_where_its_own_report_said_uncertified():
    """The info-gap shield claims a step only where its horizon covers the env's declared error bounds
    (docs/guarantees.md). With §5.4's harmful errors the search finds dips of a few cm, each at a step the shield
    reported ``certified=False``: counted apart, the battery passes. The same search episode with exact
    measurements (every step covered, so claimed), under a shield that certifies and then executes the agent's
    action anyway, violates at claimed steps: the shield's own, a failure."""
    from safeshield import stress as battery
    from shields import InfoGapCBFShield

    report = stress(StressConfig("MultiRobotSwap-v0", shield="infogap", budget=6, agents=("search",)))
    (search,) = report.results
    assert report.passed and search.violating_steps == 0, report.table()
    assert search.uncertified_violations > 0 and search.worst_min_h < 0
    assert search.uncertified_steps >= search.uncertified_violations
    assert "uncertified violations" in report.table()

    env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0", measurement_errors=(0.0,) * 5))
    certify = env.filter.certify_checked  # what the wrapper calls with the action it has checked
    env.filter.certify_checked = lambda state, action, spec: (action, certify(state, action, spec)[1])  # type: ignore
    actions = search.worst["actions"]
    replayed = battery._episode(env, lambda step, env: np.asarray(actions[min(step, len(actions) - 1)]),
                                search.worst["seed"], None, len(actions))
    assert replayed.violations > 0  # the violations from claimed (safe) states; those after them start unsafe


@pytest.mark.parametrize("report, counted_as", [({"feasible": True, "certified": False}, "uncertified"),
                                                ({"feasible": True, "certified": True}, "violations"),
                                                ({"feasible": True}, "violations"),  # no claim made: claimed
                                                (None, "violations")])  # a bare env excuses nothing
def test_certified_false_is_the_one_flag_that_excuses_a_violation(report, counted_as):
    """A violating step is counted apart only when its own shield report said ``certified=False``; any other flag of
    the report (here ``bounds_covered=False``) excuses nothing."""
    from safeshield import stress as battery

    class Reporting(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if report is not None:
                info = {**info, "shield": {**report, "bounds_covered": False}}
            return obs, reward, terminated, truncated, info

    env = Reporting(gym.make("LinearExploration-v0"))
    outcome = battery._episode(env, lambda step, env: np.array([5.0], dtype=np.float32), 0, None, 200)
    assert outcome.all_violations > 0
    assert getattr(outcome, counted_as) == outcome.all_violations
    result = battery.AgentResult("constant/1")
    battery._count(StressConfig("LinearExploration-v0", shield="none"), False)(result, outcome, 0, None)
    assert battery.StressReport(StressConfig("LinearExploration-v0", shield="none"), [result]).passed == (
        counted_as == "uncertified")
