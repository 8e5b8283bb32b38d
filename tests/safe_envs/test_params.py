"""Bad keyword arguments raise a ValueError naming the field and the value."""

import gymnasium as gym
import pytest


@pytest.mark.parametrize(
    "env_id, kwargs, match",
    [
        ("LinearExploration-v0", {"dt": -0.1}, "dt"),
        ("LinearExploration-v0", {"a1": 0.0}, "a1"),
        ("LinearExploration-v0", {"u_max": float("nan")}, "u_max"),
        ("LinearExploration-v0", {"init_fraction": 1.5}, "init_fraction"),
        ("LaneKeeping-v0", {"y_min": 0.5, "y_max": 0.4}, "empty"),
        ("LaneKeeping-v0", {"M": -1.0}, "M"),
        ("LaneKeeping-v0", {"disturbance_schedule": ((1.0, 0.0), (0.5, 0.1))}, "increasing"),
        ("LaneKeeping-v0", {"init_y": 0.6}, "init_y"),
        ("UrbanCrossing-v0", {"scenario": 4}, "scenario"),
        ("UrbanCrossing-v0", {"y_e0": -12.5, "y3_0": -12.0}, "unsafe"),
        ("UrbanCrossing-v0", {"y_cross": 10.0}, "y_cross"),
        ("UrbanCrossing-v0", {"v_max": 2.5}, "v_max"),
        ("UrbanCrossing-v0", {"v_min": float("nan")}, "v_min"),
        ("MultiRobotSwap-v0", {"n_agents": 1}, "n_agents"),
        ("MultiRobotSwap-v0", {"measurement_errors": (0.1, 0.2)}, "measurement_errors"),
        ("MultiRobotSwap-v0", {"error_direction": "sideways"}, "error_direction"),
        ("MultiRobotSwap-v0", {"safe_distance": 5.0}, "unsafe"),
        ("MultiRobotSwap-v0", {"render_mode": "ansi"}, "render_mode"),
    ],
)
def test_bad_kwargs_raise_value_error(env_id, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(env_id, **kwargs)


def test_unknown_kwarg_is_rejected():
    with pytest.raises(TypeError, match="not_a_parameter"):
        gym.make("LaneKeeping-v0", not_a_parameter=1.0)


def test_table_defaults():
    lane = gym.make("LaneKeeping-v0").unwrapped.params
    assert (lane.M, lane.Iz, lane.v0, lane.Cf, lane.Cr, lane.a, lane.b) == (
        1650.0,
        2315.3,
        27.7,
        133000.0,
        98800.0,
        1.11,
        1.59,
    )
    assert (lane.y_min, lane.y_max, lane.Q, lane.R) == (-0.45, 0.45, 2.0, 1.0)
    box = gym.make("LinearExploration-v0").unwrapped.params
    assert (box.a1, box.a2) == (1.0, 1.4)
    swap = gym.make("MultiRobotSwap-v0").unwrapped.params
    assert (swap.n_agents, swap.radius, swap.safe_distance) == (5, 3.0, 0.3)
    assert tuple(swap.errors) == (0.01, 0.01, 0.2, 0.1, 0.01)


def test_reset_from_a_given_state():
    import gymnasium as gym

    env = gym.make("LaneKeeping-v0")
    obs, _ = env.reset(seed=0, options={"state": [0.3, 0.0, 0.01, 0.0]})
    assert obs.tolist() == pytest.approx([0.3, 0.0, 0.01, 0.0])
    with pytest.raises(ValueError, match=r"options\['state'\] must be 4 finite numbers"):
        env.reset(options={"state": [0.3, 0.0]})
    with pytest.raises(ValueError, match=r"unknown options \['start'\]"):
        env.reset(options={"start": [0.0] * 4})
    with pytest.raises(ValueError, match="does not accept options"):
        gym.make("MultiRobotSwap-v0").reset(options={"state": [0.0] * 10})
