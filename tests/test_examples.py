"""The examples run and show the point: the shield removes the random agent's violations."""

import pytest

from examples.shield_demo import Args, main


def test_shield_demo_main():
    rows = main(Args(episodes=2, envs=("LinearExploration-v0", "LaneKeeping-v0"), quiet=True))
    by_key = {(r["env"], r["agent"], r["shield"]): r for r in rows}
    for env_id in ("LinearExploration-v0", "LaneKeeping-v0"):
        assert by_key[(env_id, "random", "none")]["violating_episodes"] > 0
        assert by_key[(env_id, "random", "cbf")]["violating_episodes"] == 0
        assert by_key[(env_id, "random", "cbf")]["interventions"] > 0


def test_shield_demo_rejects_bad_args():
    with pytest.raises(ValueError, match="unknown env"):
        main(Args(envs=("NoSuchEnv-v0",)))


def test_chapter2_figures(tmp_path):
    from examples.chapter2_figures import Args as FigureArgs
    from examples.chapter2_figures import main as figures

    numbers = figures(FigureArgs(out=tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig2_1_lateral_displacement.png", "fig2_2_states.png", "fig2_3_actor_weights.png", "fig2_4_critic_weights.png"]
    assert numbers["max_abs_y_with_barrier"] < 0.45 < numbers["max_abs_y_without"]
    assert numbers["iterations"] <= 10
    # Fig. 2.2: the states settle at the equilibrium of the curvature d = 0.1, not at the origin
    assert numbers["final_state"] == pytest.approx(numbers["equilibrium"], abs=1e-3)
    assert abs(numbers["equilibrium"][0]) > 0.1


@pytest.mark.slow
def test_chapter3_figures(tmp_path):
    from examples.chapter3_figures import Args as FigureArgs
    from examples.chapter3_figures import main as figures

    numbers = figures(FigureArgs(out=tmp_path, exploit_time=1.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig3_2_states.png", "fig3_3_plain.png", "fig3_4_weights.png", "fig3_5_iterations.png"]
    assert numbers["violations"] == 0 and numbers["infeasible_steps"] == 0  # Fig. 3.2
    assert numbers["plain_same_noise_diverged"]  # Fig. 3.3, left
    assert not numbers["plain_reduced_noise_diverged"] and numbers["plain_reduced_noise_violations"] > 0
    assert numbers["bound_held"]  # Fig. 3.4
    assert numbers["P_relative_error"] < 1e-4 and numbers["K_relative_error"] < 1e-4  # Fig. 3.5


def test_chapter5_figures(tmp_path):
    from examples.chapter5_figures import Args as FigureArgs
    from examples.chapter5_figures import main as figures

    numbers = figures(FigureArgs(out=tmp_path, sweep=False))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig5_2_no_error.png", "fig5_3_equal_split.png", "fig5_4_info_gap.png", "fig5_6_time_lapse.png"]
    assert numbers["no_error"][0] >= 0.3  # Fig. 5.2
    assert numbers["equal"][0] < 0.3  # Fig. 5.3: the equal split violates D_s
    assert numbers["info-gap"][0] >= 0.3 and numbers["worst-case"][0] >= 0.3  # Fig. 5.4 and the robust baseline
    assert all(reach < 40.0 for _, reach in (numbers[k] for k in ("no_error", "equal", "info-gap", "worst-case")))


def test_chapter4_figures(tmp_path):
    from examples.chapter4_figures import Args as FigureArgs
    from examples.chapter4_figures import main as figures

    numbers = figures(FigureArgs(out=tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "fig4_4_positions.png", "fig4_5_lqr_alone.png", "fig4_6_weights.png", "fig4_7_replay.png",
        "fig4_8_scenario2.png", "fig4_9_scenario3.png"]
    assert not any(numbers["crashed"].values()) and numbers["lqr_alone_crashed"]  # Figs. 4.4, 4.5b, 4.8-4.10
    assert numbers["W3_final"] == pytest.approx(-0.1, abs=1e-4)  # Fig. 4.6
    assert numbers["settle_time_replay"] < numbers["settle_time_no_replay"]  # Fig. 4.7
    assert numbers["min_speed_before_cross"] < 2.0 and numbers["ego_final"][0] < 0  # slows, stops short


@pytest.mark.slow
def test_highway_gif(tmp_path):
    pytest.importorskip("highway_env")
    from examples.highway_gif import Args as GifArgs
    from examples.highway_gif import main as gif

    numbers = gif(GifArgs(out=tmp_path / "intersection.gif"))
    assert numbers["bare_crashed"] and not numbers["shielded_crashed"] and numbers["shielded_arrived"]
    assert (tmp_path / "intersection.gif").stat().st_size > 10_000


def test_shield_video_records_the_bare_and_the_shielded_episode(tmp_path):
    from examples.shield_video import Args as VideoArgs
    from examples.shield_video import main as video

    rows = video(VideoArgs(env="LinearExploration-v0", agent="bang-bang/5", steps=40, out=tmp_path))
    bare, shielded = rows
    assert bare["violating"] > 0 and shielded["violating"] == 0 and shielded["steps"] == 40  # bare: diverges sooner
    assert all(row["file"].stat().st_size > 1000 for row in rows)
    with pytest.raises(ValueError, match="unknown shield"):
        video(VideoArgs(shield="none", out=tmp_path))


@pytest.mark.slow
def test_pettingzoo_swap_trains_with_and_without_the_shield():
    from examples.pettingzoo_swap import Args as SwapArgs
    from examples.pettingzoo_swap import main as swap

    rows = swap(SwapArgs(steps=4000, episodes=1, shield="cbf", quiet=True))
    bare, shielded, without = rows
    assert (bare["trained"], shielded["trained"], without["evaluated"]) == ("none", "cbf", "none")
    assert bare["train_violating_steps"] > 0 and shielded["train_violating_steps"] == 0
    assert shielded["violating_steps"] == 0 and shielded["min_h"] >= 0
    with pytest.raises(ValueError, match="unknown shield"):
        swap(SwapArgs(shield="magic"))



def test_nonlinear_figures(tmp_path):
    from examples.nonlinear_figures import Args as FigureArgs
    from examples.nonlinear_figures import main as figures

    numbers = figures(FigureArgs(out=tmp_path, episodes=2, quiet=True))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nonlinear_pendulum.png", "nonlinear_unicycle.png"]
    for env_name in ("pendulum", "unicycle"):
        assert numbers[env_name]["bare"]["violating_steps"] > 0
        assert numbers[env_name]["cbf"]["violating_steps"] == 0 and numbers[env_name]["cbf"]["infeasible_steps"] == 0


def test_viable_set_figure_shows_the_rows_failing_and_the_set_holding(tmp_path):
    from examples.viable_set_figure import main as figure
    from examples.viable_set_figure import trajectory

    rows, kept = trajectory("barriers"), trajectory("auto")
    assert rows["h"].min() < 0 and not rows["feasible"].all()  # what the figure shows in red
    assert kept["h"].min() >= 0 and kept["feasible"].all() and kept["speed"].max() <= 20.0 + 1e-6
    assert figure(["--out", str(tmp_path)]).stat().st_size > 10_000


@pytest.mark.slow
def test_baselines_study_runs_and_draws(tmp_path):
    from examples.baselines_study import Args as StudyArgs
    from examples.baselines_study import main as study

    figure = tmp_path / "study.png"
    summaries = study(StudyArgs(out=tmp_path / "runs", figure=figure, envs=("LinearExploration-v0",), seeds=1,
                                steps=400, quiet=True))
    rows = {(row["algo"], row["shield"]): row for row in summaries["LinearExploration-v0"]}
    assert len(rows) == 6 and figure.stat().st_size > 10_000
    assert rows["PPO", "none"]["train_violations_mean"] > 0 and rows["PPO", "cbf"]["train_violations_mean"] == 0
    assert rows["PPO", "safety-layer"]["eval_cost_mean"] >= 0 and rows["PPOLagrangian", "none"]["final_lambda_mean"] > 0
