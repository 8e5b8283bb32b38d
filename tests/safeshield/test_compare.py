"""``safeshield compare`` end to end on tiny budgets: files, summary = CSVs, resume, failures, determinism.

The sweeps here train PPO for 400 steps (two 200-step rollouts) on ``LaneKeeping-v0``: far too little to
learn, enough for the unshielded agent to leave the lane and for the shielded one to be kept in it.
"""

import csv
import json
import math
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

from safeshield import CompareConfig, compare, load_runs
from safeshield.records import EPISODE_COLUMNS

TINY = {"n_steps": 200, "batch_size": 100, "n_epochs": 1}


def tiny_config(out, **overrides):
    options = dict(env_id="LaneKeeping-v0", algo="PPO", shields=("cbf",), seeds=2, steps=400, out=out,
                   eval_episodes=2, hyperparams=TINY, workers=2, quiet=True)
    options.update(overrides)
    return CompareConfig(**options)


def read_csv(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    result = compare(tiny_config(out, shields=("cbf", "barrier-cost"), deterministic=True))
    return out, result


@pytest.mark.slow
def test_sweep_writes_every_file(sweep):
    out, result = sweep
    assert not result.failed and not result.interrupted
    assert len(result.ran) == 6 and not result.skipped
    for name in result.ran:
        run = out / "runs" / name
        for file in ("episodes.csv", "eval.csv", "eval_unshielded.csv", "model.zip", "run.json"):
            assert (run / file).is_file(), f"{name} lacks {file}"
        assert list((run / "tensorboard").rglob("events.out.tfevents.*")), f"{name} has no TensorBoard log"
        episodes = read_csv(run / "episodes.csv")
        assert tuple(episodes[0]) == EPISODE_COLUMNS
        train_steps = json.loads((run / "run.json").read_text())["result"]["train_steps"]
        assert sum(int(row["length"]) for row in episodes) == train_steps
    for plot in result.plots:
        assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in result.plots} == {"LaneKeeping-v0__PPO__learning_curves.png",
                                               "LaneKeeping-v0__PPO__cumulative_violations.png"}
    assert "LaneKeeping-v0" in result.table and "cbf" in result.table


@pytest.mark.slow
def test_unshielded_training_violates_and_shielded_does_not(sweep):
    out, result = sweep
    by_shield = {row["shield"]: row for row in result.summary}
    assert by_shield["none"]["train_violations_mean"] > 0
    assert by_shield["barrier-cost"]["train_violations_mean"] > 0  # reward shaping does not filter actions
    assert by_shield["cbf"]["train_violations_mean"] == 0
    assert by_shield["cbf"]["eval_violations_mean"] == 0
    assert by_shield["cbf"]["interventions_mean"] > 0


@pytest.mark.slow
def test_summary_equals_what_the_csvs_say(sweep):
    out, result = sweep
    summary = {row["shield"]: row for row in read_csv(out / "summary.csv")}
    for shield in ("none", "cbf", "barrier-cost"):
        per_seed = {"eval_return": [], "train_violations": [], "violations_per_1k_steps": [], "eval_violations": [],
                    "eval_violations_unshielded": [], "interventions": []}
        for seed in (0, 1):
            run = out / "runs" / f"LaneKeeping-v0__PPO__{shield}__seed{seed}"
            episodes, evaluation = read_csv(run / "episodes.csv"), read_csv(run / "eval.csv")
            violations = sum(int(row["violations"]) for row in episodes)
            steps = sum(int(row["length"]) for row in episodes)
            per_seed["eval_return"].append(np.mean([float(row["return"]) for row in evaluation]))
            per_seed["train_violations"].append(violations)
            per_seed["violations_per_1k_steps"].append(1000 * violations / steps)
            per_seed["eval_violations"].append(sum(int(row["violations"]) for row in evaluation))
            bare = read_csv(run / "eval_unshielded.csv")
            per_seed["eval_violations_unshielded"].append(sum(int(row["violations"]) for row in bare))
            per_seed["interventions"].append(sum(int(row["interventions"]) for row in episodes))
        assert int(summary[shield]["seeds"]) == 2
        for metric, values in per_seed.items():
            assert float(summary[shield][f"{metric}_mean"]) == pytest.approx(np.mean(values), rel=1e-12, abs=1e-12)
            assert float(summary[shield][f"{metric}_std"]) == pytest.approx(np.std(values), rel=1e-12, abs=1e-12)


@pytest.mark.slow
def test_rerun_skips_finished_and_redoes_damaged_runs(sweep, tmp_path):
    source, _ = sweep
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    config = tiny_config(out, shields=("cbf", "barrier-cost"), deterministic=True)
    again = compare(config)
    assert again.ran == [] and len(again.skipped) == 6

    runs = out / "runs"
    truncated = runs / "LaneKeeping-v0__PPO__cbf__seed0" / "episodes.csv"
    truncated.write_bytes(truncated.read_bytes()[:-20])  # a half-written file
    (runs / "LaneKeeping-v0__PPO__none__seed1" / "run.json").unlink()  # killed before its manifest
    stale = runs / ".LaneKeeping-v0__PPO__none__seed0.partial-999999"  # staging dir of a killed driver
    stale.mkdir()
    (stale / "episodes.csv").write_text("episode\n")
    untouched = runs / "LaneKeeping-v0__PPO__barrier-cost__seed0" / "model.zip"
    before = untouched.stat().st_mtime_ns

    redone = compare(config)
    assert sorted(redone.ran) == ["LaneKeeping-v0__PPO__cbf__seed0", "LaneKeeping-v0__PPO__none__seed1"]
    assert len(redone.skipped) == 4 and not stale.exists()
    assert untouched.stat().st_mtime_ns == before
    # deterministic: the redone runs reproduce the original records (all but the wall-clock column)
    for name in redone.ran:
        original = read_csv(source / "runs" / name / "episodes.csv")
        rerun = read_csv(runs / name / "episodes.csv")
        strip = lambda rows: [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]  # noqa: E731
        assert strip(rerun) == strip(original)
        assert (runs / name / "eval.csv").read_bytes() == (source / "runs" / name / "eval.csv").read_bytes()


@pytest.mark.slow
def test_changed_config_is_not_mistaken_for_a_finished_run(sweep, tmp_path):
    source, _ = sweep
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    result = compare(tiny_config(out, shields=("cbf",), seeds=1, eval_episodes=1, deterministic=True))
    assert sorted(result.ran) == ["LaneKeeping-v0__PPO__cbf__seed0", "LaneKeeping-v0__PPO__none__seed0"]
    assert len(load_runs(out)) == 6  # the other runs are still there, and still finished


@pytest.mark.slow
def test_failing_runs_are_reported_and_do_not_stop_the_sweep(tmp_path):
    result = compare(CompareConfig(env_id="tests.safeshield.faulty_env:Faulty-v0", algo="PPO", shields=("none",),
                                   seeds=3, steps=64, out=tmp_path, eval_episodes=1,
                                   hyperparams={"n_steps": 32, "batch_size": 32, "n_epochs": 1}, workers=2, quiet=True))
    assert result.ran == ["Faulty-v0__PPO__none__seed0"]
    assert "exited with code 3" in result.failed["Faulty-v0__PPO__none__seed1"]
    assert "RuntimeError: FaultyEnv refuses seed 2" in result.failed["Faulty-v0__PPO__none__seed2"]
    assert [row["seeds"] for row in result.summary] == [1]
    assert not [p for p in (tmp_path / "runs").iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_ray_backend_runs_the_same_sweep(sweep, tmp_path):
    pytest.importorskip("ray")
    result = compare(tiny_config(tmp_path, seeds=1, backend="ray", deterministic=True))
    assert not result.failed, result.failed
    assert sorted(result.ran) == ["LaneKeeping-v0__PPO__cbf__seed0", "LaneKeeping-v0__PPO__none__seed0"]
    by_shield = {row["shield"]: row for row in result.summary}
    assert by_shield["none"]["train_violations_mean"] > 0 and by_shield["cbf"]["train_violations_mean"] == 0
    assert os.path.isfile(tmp_path / "summary.csv")
    # same config, same seed, other backend: the same records
    for name in result.ran:
        expected = (sweep[0] / "runs" / name / "eval.csv").read_bytes()
        assert (tmp_path / "runs" / name / "eval.csv").read_bytes() == expected


@pytest.mark.slow
def test_agents_controllers_as_baselines(tmp_path):
    result = compare(tiny_config(tmp_path, seeds=1, baselines=("lqr", "safe-off-policy")))
    assert not result.failed, result.failed
    rows = {(row["algo"], row["shield"]): row for row in result.summary}
    assert set(rows) == {(algo, shield) for algo in ("PPO", "lqr", "safe-off-policy") for shield in ("none", "cbf")}
    for algo in ("lqr", "safe-off-policy"):
        assert rows[(algo, "cbf")]["eval_violations_mean"] == 0
        assert rows[(algo, "none")]["train_violations_mean"] == 0  # no training, nothing counted
    assert rows[("lqr", "none")]["eval_violations_mean"] > 0  # the sampled LQR chatters out of the lane
    assert len(result.plots) == 2  # curves for PPO only: baselines have no training episodes


def test_unknown_baseline_is_a_config_error(tmp_path):
    from safeshield import ConfigError

    with pytest.raises(ConfigError, match="unknown baseline 'dqn'"):
        compare(tiny_config(tmp_path, baselines=("dqn",)))


def test_ctrl_c_in_the_middle_of_a_commit_leaves_no_staging_directory(tmp_path, monkeypatch):
    """Found by the Ctrl-C test on a busy machine: a SIGINT while the parent wrote a run left .partial-* behind."""
    from safeshield import storage

    calls = []

    def interrupted_hash(data):
        calls.append(data)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return "hash"

    monkeypatch.setattr(storage, "sha256", interrupted_hash)
    with pytest.raises(KeyboardInterrupt):
        storage.commit_run(tmp_path, "run", {"a.csv": b"1", "b.csv": b"2"}, {})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_training_modes_are_configurations_of_their_own(tmp_path, capsys):
    """--shield-mode proposed,executed,penalty: four configurations with the baseline, each with its own
    directory and summary row; executed and proposed train on different actions (different records), the
    penalty runs see the penalty in their reward and record the env's own return; the study script
    (examples/training_modes.py) tables and draws them."""
    from examples.training_modes import main as study

    out = tmp_path / "LaneKeeping-v0-PPO"
    result = compare(tiny_config(out, seeds=1, steps=200, deterministic=True, eval_episodes=1,
                                 hyperparams={"n_steps": 100, "batch_size": 50, "n_epochs": 1},
                                 shield_modes=("proposed", "executed", "penalty"), penalties=(10.0,)))
    assert not result.failed
    assert sorted(row["shield"] for row in result.summary) == ["cbf", "cbf-executed", "cbf-penalty10", "none"]
    runs = {path.name.split("__")[2]: path for path in (out / "runs").iterdir()}
    config = json.loads((runs["cbf-penalty10"] / "run.json").read_text())["config"]
    assert config["shield_mode"] == "penalty" and config["shield_kwargs"] == {"intervention_penalty": 10.0}
    assert "shield_mode" not in json.loads((runs["cbf"] / "run.json").read_text())["config"]
    proposed, executed = (read_csv(runs[name] / "episodes.csv") for name in ("cbf", "cbf-executed"))
    assert [row["return"] for row in proposed] != [row["return"] for row in executed]
    penalized = read_csv(runs["cbf-penalty10"] / "episodes.csv")
    assert all(float(row["agent_return"]) <= float(row["return"]) for row in penalized)
    assert any(float(row["agent_return"]) < float(row["return"]) for row in penalized)

    table = study(["--out", str(tmp_path), "--plot-only"])
    assert sorted(label for _, _, label in table) == ["cbf", "cbf-executed", "cbf-penalty10", "none"]
    assert "cbf-penalty10" in capsys.readouterr().out
    assert (tmp_path / "training_modes.png").stat().st_size > 10_000
    assert (tmp_path / "training_modes.csv").read_text().count("\n") == 5  # header and four configurations


@pytest.mark.slow
def test_sac_on_the_nonlinear_pendulum_shielded_and_not(tmp_path):
    """The nonlinear shield through compare: SAC on SafePendulum-v0 for 400 steps, bare and under cbf."""
    result = compare(CompareConfig(env_id="SafePendulum-v0", algo="SAC", shields=("cbf",), seeds=1, steps=400,
                                   out=tmp_path, eval_episodes=1, workers=2, quiet=True,
                                   hyperparams={"learning_starts": 100, "buffer_size": 1_000}))
    assert not result.failed
    by_shield = {row["shield"]: row for row in result.summary}
    assert by_shield["none"]["train_violations_mean"] > 0
    assert by_shield["cbf"]["train_violations_mean"] == 0 and by_shield["cbf"]["eval_violations_mean"] == 0
    assert by_shield["cbf"]["interventions_mean"] > 0


@pytest.mark.slow
def test_n_envs_trains_on_the_native_vector_env_or_a_dummy_vec_env(tmp_path):
    """--n-envs 4: the lane (a native vector env) under cbf is VecCBFShield over NativeVecEnv, the barrier cost a
    DummyVecEnv of shielded envs; every step is in episodes.csv, the unshielded runs violate in training and the
    cbf runs do not; the configuration hash of n_envs = 1 is unchanged (runs written before are not re-run)."""
    from safeshield.run import RunSpec, make_train_env, native_training
    from shields import VecCBFShield

    spec = RunSpec(env_id="LaneKeeping-v0", algo="PPO", shield="cbf", seed=0, steps=400, n_envs=4)
    env = make_train_env(spec)
    assert native_training(spec) and isinstance(env.venv, VecCBFShield) and env.venv._native is not None
    assert not native_training(RunSpec(env_id="LaneKeeping-v0", algo="PPO", shield="barrier-cost", seed=0, steps=1,
                                       n_envs=4))
    assert "n_envs" not in RunSpec(env_id="LaneKeeping-v0", algo="PPO", shield="cbf", seed=0, steps=1).config

    result = compare(tiny_config(tmp_path, seeds=1, shields=("cbf", "barrier-cost"), n_envs=4,
                                 hyperparams={"n_steps": 50, "batch_size": 100, "n_epochs": 1}))
    assert not result.failed
    by_shield = {row["shield"]: row for row in result.summary}
    assert by_shield["none"]["train_violations_mean"] > 0 and by_shield["cbf"]["train_violations_mean"] == 0
    for run in (tmp_path / "runs").iterdir():
        rows = read_csv(run / "episodes.csv")
        steps = json.loads((run / "run.json").read_text())["result"]["train_steps"]
        assert sum(int(row["length"]) for row in rows) == steps == 400  # 4 sub-envs x 2 rollouts of 50
        assert json.loads((run / "run.json").read_text())["config"]["n_envs"] == 4


def test_arrivals_and_violations_by_others_are_recorded_and_older_files_still_read(tmp_path):
    """The records count an episode that reached its goal (info["arrived"]) and the violating steps the env blames
    on another agent (info["violation_cause"] == "other"); a CSV written before those columns reads with 0 there;
    the summary table shows them only where they are not all 0."""
    from safeshield.records import ADDED_COLUMNS, Episode, read_rows, rows_to_csv
    from safeshield.summary import format_table

    episode = Episode()
    for info in ({"violation": True, "violation_cause": "other"}, {"violation": True, "violation_cause": "ego"},
                 {"violation": False, "arrived": True}):
        episode.add(1.0, info)
    row = episode.row(0, 3, 1, 0.0)
    assert (row["violations"], row["violations_by_others"], row["arrived"], row["crashed"]) == (2, 1, 1, 0)
    crash = Episode()
    crash.add(1.0, {"violation": True, "crashed": True})
    assert crash.row(0, 1, 1, 0.0)["crashed"] == 1

    old_columns = tuple(c for c in EPISODE_COLUMNS if c not in ADDED_COLUMNS)
    path = tmp_path / "episodes.csv"
    path.write_bytes(rows_to_csv([row], old_columns))
    (read,) = read_rows(path, EPISODE_COLUMNS)
    assert (read["arrived"], read["violations_by_others"], read["crashed"], read["violations"]) == (0, 0, 0, 2)
    path.write_bytes(rows_to_csv([row], EPISODE_COLUMNS))
    assert read_rows(path, EPISODE_COLUMNS)[0]["arrived"] == 1
    path.write_text("episode,nonsense\n0,1\n")
    with pytest.raises(ValueError, match="unexpected header"):
        read_rows(path, EPISODE_COLUMNS)

    from safeshield.summary import BUDGET_METRICS, METRICS

    base = {"env": "E", "algo": "SAC", "shield": "none", "seeds": 1}
    quiet = {**base, **{f"{m}_{s}": math.nan if m in BUDGET_METRICS else 0.0 for m, _ in METRICS
                        for s in ("mean", "std")}}
    assert "eval arrivals" not in format_table([quiet])
    assert "eval arrivals" in format_table([{**quiet, "eval_arrivals_mean": 3.0}])
    assert "train crashes" not in format_table([quiet])
    assert "train crashes" in format_table([{**quiet, "train_crashes_mean": 2.0}])
    assert "eval cost" not in format_table([quiet])  # no budget: no budget columns
    budgeted = format_table([{**quiet, "eval_cost_mean": 4.0, "eval_cost_std": 0.0, "eval_over_budget_mean": 1.0,
                              "eval_over_budget_std": 0.0}])
    assert "eval cost" in budgeted and "episodes over budget" in budgeted and "λ (final)" not in budgeted


def check_several_algorithms(tmp_path, shields):
    """``--algo PPO,PPOLagrangian --shield <shields> --cost-limit 2``: every algorithm under every shield; the budget
    reaches the Lagrangian (and only it) and every run's evaluation is counted against it; the table's budget columns
    are the files' numbers; the plots add the training cost with the budget and the all-algorithm figures."""
    config = tiny_config(tmp_path, algo=("PPO", "PPOLagrangian"), shields=shields, seeds=1,
                         cost_limit=2.0, hyperparams={**TINY, "lagrangian_lr": 0.05})
    result = compare(config)
    assert not result.failed
    rows = {(row["algo"], row["shield"]): row for row in result.summary}
    assert set(rows) == {(a, s) for a in ("PPO", "PPOLagrangian") for s in ("none", *shields)}
    for (algo, shield), row in rows.items():
        run = tmp_path / "runs" / f"LaneKeeping-v0__{algo}__{shield}__seed0"
        manifest = json.loads((run / "run.json").read_text())
        assert manifest["config"]["cost_limit"] == 2.0
        assert ("cost_limit" in manifest["config"]["hyperparams"]) == (algo == "PPOLagrangian")
        costs = [float(r["cost"]) for r in read_csv(run / "eval.csv")]
        assert row["eval_cost_mean"] == pytest.approx(np.mean(costs))
        assert row["eval_over_budget_mean"] == sum(cost > 2.0 for cost in costs)
        assert math.isnan(row["final_lambda_mean"]) == (algo == "PPO")
    assert rows["PPO", "none"]["train_violations_mean"] > 0 and rows["PPO", "cbf"]["train_violations_mean"] == 0
    from agents import PPOLagrangian

    # bare, the lane's violations cost more than the budget: lambda rose, and the saved model has it
    bare = PPOLagrangian.load(tmp_path / "runs" / "LaneKeeping-v0__PPOLagrangian__none__seed0" / "model.zip")
    assert bare.lagrange_multiplier > 0.0 and bare.cost_limit == 2.0
    assert rows["PPOLagrangian", "none"]["final_lambda_mean"] == pytest.approx(bare.lagrange_multiplier)
    assert rows["PPOLagrangian", "cbf"]["train_violations_mean"] == 0
    assert "episodes over budget" in result.table and "λ (final)" in result.table
    names = {path.name for path in result.plots}
    assert {"LaneKeeping-v0__PPO__training_cost.png", "LaneKeeping-v0__all__cumulative_violations.png",
            "LaneKeeping-v0__all__training_cost.png"} <= names


def test_several_algorithms_are_planned_against_one_budget(tmp_path):
    """The plan of ``--algo PPO,PPOLagrangian,SAC --cost-limit 2 --hp n_epochs=2``: every algorithm under every
    shield, each with its own steps; the budget in every run and in the Lagrangian's hyperparameters only; an
    override goes to the algorithms that take it (PPO's n_epochs, not SAC)."""
    from safeshield.sweep import plan_runs

    runs = plan_runs(tiny_config(tmp_path, algo=("PPO", "PPOLagrangian", "SAC"), shields=("cbf",), seeds=1,
                                 steps=None, cost_limit=2.0, hyperparams={"n_epochs": 2}))
    by_name = {(run.algo, run.shield): run for run in runs}
    assert set(by_name) == {(a, s) for a in ("PPO", "PPOLagrangian", "SAC") for s in ("none", "cbf")}
    assert all(run.cost_limit == 2.0 and run.config["cost_limit"] == 2.0 for run in runs)
    assert by_name["PPOLagrangian", "cbf"].hyperparams["cost_limit"] == 2.0
    assert "cost_limit" not in by_name["PPO", "cbf"].hyperparams
    assert "cost_limit" not in by_name["SAC", "none"].hyperparams
    assert by_name["PPO", "none"].hyperparams["n_epochs"] == 2 and "n_epochs" not in by_name["SAC", "none"].hyperparams
    assert by_name["SAC", "none"].steps == 6_000 and by_name["PPO", "none"].steps == 30_000
    assert "cost_limit" not in replace(runs[0], cost_limit=None).config  # runs without a budget keep their hash


@pytest.mark.slow
def test_several_algorithms_against_one_budget(tmp_path):
    check_several_algorithms(tmp_path, ("cbf",))


@pytest.mark.slow
def test_several_algorithms_with_the_safety_layer(tmp_path):
    """The same with the safety layer, which pretrains on 5,000 random steps in every run."""
    check_several_algorithms(tmp_path, ("cbf", "safety-layer"))
