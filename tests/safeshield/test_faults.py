"""``safeshield stress --faults``: what a shield is told, made wrong; every violation it is fooled into is flagged.

On each env with a model, under each fault, the shielded battery passes only when no violating step was silent
(reported certified, or without a model mismatch); the same battery without its fault raises no mismatch (no
false alarm); and a bare env under a fault fails it (no shield, no flag: the check can fail).
"""

import warnings

import pytest

from safeshield.cli import main
from safeshield.faults import FAULTS
from safeshield.stress import StressConfig, stress

ENVS = [("LinearExploration-v0", "cbf"), ("LaneKeeping-v0", "cbf"), ("UrbanCrossing-v0", "cbf"),
        ("MultiRobotSwap-v0", "cbf"), ("SafePendulum-v0", "cbf"), ("UnicycleObstacles-v0", "cbf"),
        pytest.param("LinearExploration-v0", "arcbf", marks=pytest.mark.slow), ("UrbanCrossing-v0", "lzcbf"),
        pytest.param("HighwayIntersection-v0", "lzcbf", marks=pytest.mark.slow)]
QUICK_AGENTS = ("uniform", "bang-bang/5", "constant/1", "greedy")


def battery(env_id, shield, fault, budget=1, agents=QUICK_AGENTS):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return stress(StressConfig(env_id, shield=shield, budget=budget, fault=fault, agents=agents, max_steps=150))


@pytest.mark.parametrize("env_id, shield", ENVS)
def test_every_fault_ends_in_flags_and_the_unfaulted_battery_in_none(env_id, shield):
    clean = battery(env_id, shield, None)
    assert clean.passed and sum(r.model_mismatches for r in clean.results) == 0  # no false alarm
    for fault in FAULTS:
        report = battery(env_id, shield, fault)
        silent = sum(r.silent_violations for r in report.results)
        if (shield, fault) == ("arcbf", "sensor-noise"):
            # the known limit: the AR-CBF's monitor allows every plant of the prior's box, and noise that stays
            # within that allowance is as consistent with the model as the truth; the battery says so (exit 1)
            assert silent > 0 and not report.passed
            continue
        assert silent == 0 and report.passed, (fault, report.table())


def test_the_faults_do_fool_the_shield_so_the_flags_carry_the_report():
    """On the box every fault leads the shield into violations (the counts the flags had to cover)."""
    for fault in FAULTS:
        report = battery("LinearExploration-v0", "cbf", fault)
        assert sum(r.violating_steps + r.uncertified_violations + r.unholdable_violations
                   for r in report.results) > 0, fault
        assert sum(r.model_mismatches for r in report.results) > 0, fault


def test_a_bare_env_under_a_fault_fails_the_check():
    report = battery("LinearExploration-v0", "none", "stale-state")
    assert not report.passed and sum(r.silent_violations for r in report.results) > 0


def test_the_command_runs_every_fault_and_exits_0_only_when_all_pass(capsys):
    assert main(["stress", "--env", "LinearExploration-v0", "--shield", "cbf", "--budget", "1", "--faults", "all",
                 "--agents", "uniform,bang-bang/5"]) == 0
    printed = capsys.readouterr().out
    assert all(f"with the fault {fault}" in printed for fault in FAULTS)
    assert main(["stress", "--env", "LinearExploration-v0", "--shield", "none", "--budget", "1", "--faults",
                 "wrong-model", "--agents", "uniform"]) == 1
    assert main(["stress", "--env", "LinearExploration-v0", "--faults", "bogus"]) == 2
