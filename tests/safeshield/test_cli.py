"""The ``safeshield`` command line: one-line errors with exit code 2, evaluate, plot, Ctrl-C and resume."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safeshield.cli import main
from tests.safeshield.test_compare import read_csv

TINY_ARGS = ["--steps", "400", "--hp", "n_steps=200", "--hp", "batch_size=100", "--hp", "n_epochs=1",
             "--eval-episodes", "1", "--quiet"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["compare", "--env", "NoSuchEnv-v0"], "cannot make env 'NoSuchEnv-v0'"),
        (["compare", "--env", "Pendulum-v1", "--shield", "cbf"], "shield 'cbf' does not apply to Pendulum-v1"),
        (["compare", "--env", "Pendulum-v1", "--shield", "barrier-cost"], "shield 'barrier-cost' does not apply"),
        (["compare", "--steps", "-5"], "--steps: must be >= 1, got -5"),
        (["compare", "--steps", "ten"], "--steps: expected a whole number, got 'ten'"),
        (["compare", "--seeds", "0"], "--seeds: must be >= 1, got 0"),
        (["compare", "--shield", "magic"], "unknown shield 'magic'"),
        (["compare", "--algo", "DQN"], "unknown algorithm 'DQN'"),
        (["compare", "--hp", "learning_rat=1e-3"], "PPO takes no hyperparameter 'learning_rat'"),
        (["compare", "--hp", "oops"], "--hp must look like KEY=VALUE"),
        (["compare", "--hp", "bogus=1", "--algo", "PPO,SACLagrangian"],
         "no algorithm of PPO, SACLagrangian takes the hyperparameter 'bogus'"),
        (["compare", "--algo", "PPO,Bogus"], "unknown algorithm 'Bogus'"),
        (["compare", "--algo", "PPOLagrangian", "--cost-limit", "nan"], "--cost-limit must be a finite number >= 0"),
        (["compare", "--algo", "PPOLagrangian", "--hp", "bogus=1"], "PPOLagrangian takes no hyperparameter 'bogus'"),
        (["compare", "--env-kwarg", "no_such_param=1"], "bad env argument for LaneKeeping-v0"),
        (["evaluate", "no/such/model.zip", "--env", "LaneKeeping-v0"], "neither a model file nor a controller"),
        (["evaluate", "lqr", "--env", "Pendulum-v1", "--shield", "cbf"], "does not apply to Pendulum-v1"),
        (["plot", "/nonexistent/dir"], "no finished runs under /nonexistent/dir/runs"),
        (["compare", "--shield-mode", "imitate"], "unknown shield mode 'imitate'"),
        (["compare", "--shield-mode", "penalty", "--penalty", "1,-2"], "--penalty: expected finite numbers > 0"),
        (["compare", "--shield", "barrier-cost", "--shield-mode", "executed"], "barrier-cost only shapes the reward"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_code_2(argv, message, capsys, tmp_path):
    assert main(argv + (["--out", str(tmp_path)] if argv[0] == "compare" else [])) == 2
    captured = capsys.readouterr()
    assert message in captured.err
    assert captured.err.count("\n") == 1 and captured.out == ""
    assert not list(tmp_path.iterdir())  # nothing written


def test_evaluate_a_controller_with_and_without_the_shield(capsys, tmp_path):
    csv_path = str(tmp_path / "a.csv")
    assert main(["evaluate", "lqr", "--env", "UrbanCrossing-v0", "--episodes", "3", "--csv", csv_path]) == 0
    unshielded = read_csv(tmp_path / "a.csv")
    assert main(["evaluate", "lqr", "--env", "UrbanCrossing-v0", "--shield", "cbf", "--episodes", "3",
                 "--csv", str(tmp_path / "b.csv")]) == 0
    shielded = read_csv(tmp_path / "b.csv")
    assert all(int(row["violations"]) > 0 for row in unshielded)  # the LQR crashes (thesis Fig. 4.5b)
    assert all(int(row["violations"]) == 0 for row in shielded)
    assert "violating steps 0 in 0/3 episodes" in capsys.readouterr().out


@pytest.mark.slow
def test_compare_then_evaluate_its_model_then_plot(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["compare", "--seeds", "1", "--workers", "1", "--out", str(out)] + TINY_ARGS) == 0
    printed = capsys.readouterr().out
    assert "Full-size study" not in printed  # --steps was given: this is no quick default run
    assert "2 run(s) trained, 0 finished earlier and skipped, 0 failed" in printed
    model = out / "runs" / "LaneKeeping-v0__PPO__cbf__seed0" / "model.zip"
    assert main(["evaluate", str(model), "--env", "LaneKeeping-v0", "--env-kwarg", "terminate_on_violation=False",
                 "--shield", "cbf", "--episodes", "2"]) == 0
    assert "violating steps 0 in 0/2 episodes" in capsys.readouterr().out

    summary = (out / "summary.csv").read_bytes()
    shutil.rmtree(out / "plots")
    (out / "summary.csv").unlink()
    assert main(["plot", str(out)]) == 0
    assert (out / "summary.csv").read_bytes() == summary
    assert sorted(p.name for p in (out / "plots").iterdir()) == [
        "LaneKeeping-v0__PPO__cumulative_violations.png", "LaneKeeping-v0__PPO__learning_curves.png"]


def _finished(out: Path):
    runs = out / "runs"
    return sorted(p.name for p in runs.glob("*") if (p / "run.json").is_file()) if runs.is_dir() else []


@pytest.mark.slow
def test_ctrl_c_then_the_same_command_resumes(tmp_path):
    """Ctrl-C while runs are in progress exits 130 and keeps the finished runs; the same command trains the rest.

    The runs of training seed 1 are held at their first reset (tests/safeshield/held_env.py) until the Ctrl-C,
    so the signal always finds unfinished runs, on a loaded machine too; the seed-0 runs finish first."""
    from tests.safeshield.held_env import HOLD_SEED

    out = tmp_path / "study"
    command = [sys.executable, "-m", "safeshield.cli", "compare", "--env",
               "tests.safeshield.held_env:HeldLaneKeeping-v0", "--seeds", "2", "--workers", "2",
               "--out", str(out)] + TINY_ARGS
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, env={**os.environ, HOLD_SEED: "1"})
    deadline = time.monotonic() + 900  # a bound on a stalled run, not a timing the test relies on
    while not _finished(out) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.1)
    assert _finished(out), f"no run finished (return code {process.poll()})"
    os.killpg(process.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group, workers included
    _, err = process.communicate(timeout=120)
    first = _finished(out)
    assert process.returncode == 130, err
    assert "re-run the same command" in err
    assert 1 <= len(first) <= 2 and all(name.endswith("seed0") for name in first)
    assert not [p for p in (out / "runs").iterdir() if p.name.startswith(".")]

    environment = {key: value for key, value in os.environ.items() if key != HOLD_SEED}
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=600, env=environment)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{4 - len(first)} run(s) trained, {len(first)} finished earlier and skipped" in resumed.stdout
    assert len(_finished(out)) == 4


def test_evaluate_algorithm_2_under_the_arcbf_shield(capsys):
    """Algorithm 2's learned gain, evaluated through the AR-CBF shield by name; refused where the env has no prior."""
    assert main(["evaluate", "safe-stable-off-policy", "--env", "LinearExploration-v0", "--shield", "arcbf",
                 "--episodes", "3"]) == 0
    assert "violating steps 0 in 0/3 episodes" in capsys.readouterr().out
    assert main(["evaluate", "lqr", "--env", "UrbanCrossing-v0", "--shield", "arcbf", "--episodes", "1"]) == 2
    assert "offers no .model_prior" in capsys.readouterr().err


def test_evaluate_the_swarm_under_the_info_gap_shield(capsys):
    """Exact measurements: no violation. (With §5.4's errors the plain-LQR swap deadlocks at the centre and
    the measured pairs sit up to 1 cm inside D_s, within the 0.133 m steady-dip bound: see the README.)"""
    assert main(["evaluate", "lqr", "--env", "MultiRobotSwap-v0", "--env-kwarg", "measurement_errors=(0,0,0,0,0)",
                 "--shield", "infogap", "--episodes", "1"]) == 0
    assert "violating steps 0 in 0/1 episodes" in capsys.readouterr().out
    assert main(["evaluate", "lqr", "--env", "LinearExploration-v0", "--shield", "infogap", "--episodes", "1"]) == 2
    assert "no pairwise distance barriers" in capsys.readouterr().err


def test_certify_exits_0_certified_1_not_and_2_on_bad_arguments(tmp_path, capsys):
    assert main(["certify", "--env", "LinearExploration-v0", "--resets", "20", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "CERTIFIED (fourier-motzkin+lp)" in out and "20 of 20" in out
    assert (tmp_path / "certified_set_x1_x2.png").stat().st_size > 1000
    assert main(["certify", "--env", "UrbanCrossing-v0", "--resets", "2", "--out", str(tmp_path / "urban")]) == 0
    out = capsys.readouterr().out  # the headways' viable sets: certified, unbounded along the road (no slices)
    assert "CERTIFIED (invariant-subset (moving))" in out and "0 outside their viable set" in out
    assert "no pictures written: the certified set is unbounded" in out
    with pytest.warns(UserWarning, match="headway"):
        assert main(["certify", "--env", "UrbanCrossing-v0", "--resets", "2", "--keep", "barriers"]) == 1
    out = capsys.readouterr().out
    assert "NOT CERTIFIED (fourier-motzkin+lp (moving))" in out and "motion assumption" in out
    assert main(["certify", "--env", "NoSuchEnv-v0"]) == 2
    assert main(["certify", "--env", "LinearExploration-v0", "--shield", "arcbf", "--keep", "subset"]) == 2
    assert "--keep applies to --shield cbf only" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="ARCBFShield"):
        assert main(["certify", "--env", "LinearExploration-v0", "--shield", "arcbf", "--resets", "2"]) == 1
    assert "NOT CERTIFIED (vertices+lp (robust))" in capsys.readouterr().out
    assert main(["certify", "--env", "LinearExploration-v0", "--shield", "cbf", "--shield-kwarg", "keep=subset",
                 "--resets", "2"]) == 0
    assert main(["certify", "--env", "LinearExploration-v0", "--shield", "arcbf", "--shield-kwarg", "bogus=1"]) == 2
    assert "unexpected keyword argument 'bogus'" in capsys.readouterr().err


def test_certify_and_stress_default_to_the_first_shield_that_applies(capsys):
    pytest.importorskip("highway_env")
    # the highway's barriers move unforecast, so cbf does not apply there; without --shield both commands take lzcbf
    assert main(["certify", "--env", "HighwayIntersection-v0", "--resets", "3"]) == 0
    assert "HighwayIntersection-v0 under lzcbf" in capsys.readouterr().out
    assert main(["certify", "--env", "HighwayIntersection-v0", "--shield", "cbf"]) == 2
    assert "barriers move without a forecast" in capsys.readouterr().err
    assert main(["stress", "--env", "HighwayIntersection-v0", "--budget", "1", "--max-steps", "3",
                 "--agents", "uniform"]) == 0
    assert "HighwayIntersection-v0 under lzcbf" in capsys.readouterr().out
    assert main(["stress", "--env", "CartPole-v1", "--budget", "1"]) == 2  # no barriers: nothing applies
    error = capsys.readouterr().err
    assert "no shield applies to CartPole-v1" in error and "exposes no .safety" in error
    assert main(["certify", "--env", "NoSuchEnv-v0"]) == 2
    assert "cannot make 'NoSuchEnv-v0'" in capsys.readouterr().err


def test_certify_proves_the_pendulum_and_draws_its_kept_set(tmp_path, capsys):
    assert main(["certify", "--env", "SafePendulum-v0", "--resets", "20", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "CERTIFIED (lipschitz-cells)" in out and "20 of 20" in out
    assert (tmp_path / "certified_set_x1_x2.png").stat().st_size > 1000
    with pytest.warns(UserWarning, match="no action was found"):
        assert main(["certify", "--env", "SafePendulum-v0", "--env-kwarg", "theta_max=0.5", "--resets", "2"]) == 1
    assert "counterexample state" in capsys.readouterr().out
