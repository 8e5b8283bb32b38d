"""Gymnasium environments of *Safe Control Design for Uncertain Systems* (Z. Marvi, 2021).

Importing the package registers the environments (safe to import twice):

==========================  =======  ===============================================================
id                          chapter  plant and safe set
==========================  =======  ===============================================================
``LaneKeeping-v0``          2        lateral vehicle model, ``|y| <= 0.45`` m, curvature step
``LinearExploration-v0``    3        unstable 2-state linear plant (3.37), box (3.38)
``UrbanCrossing-v0``        4        ego double integrator, crossing and lead vehicles, headway (4.39)
``MultiRobotSwap-v0``       5        ``N`` single integrators swapping across a circle, ``D_s`` (5.7)
``HighwayIntersection-v0``  4        highway-env's intersection, ego acceleration, headways (4.39)
``SafePendulum-v0``         beyond   Gymnasium's Pendulum-v1 with ``|theta| <= 0.3`` rad, a safety wrapper
``UnicycleObstacles-v0``    beyond   unicycle to a goal among circular obstacles, distance barriers
==========================  =======  ===============================================================

Every env exposes ``safety`` (:class:`~safe_envs.spec.SafetySpec`) and ``model`` (a
:class:`~safe_envs.spec.LinearModel`, or a :class:`~safe_envs.spec.ControlAffineModel` for the last two); see
:mod:`safe_envs.spec`. They are attributes of ``env.unwrapped``, except ``SafePendulum-v0``'s, which its safety
wrapper supplies (read them with ``env.get_wrapper_attr``).

Example:
    >>> import gymnasium as gym
    >>> env = gym.make("safe_envs:LinearExploration-v0")
    >>> env.unwrapped.model.A.tolist()
    [[0.0, 1.0], [1.0, 2.0]]
"""

import gymnasium

from safe_envs.spec import (
    AffineBarrier,
    Barrier,
    ControlAffineModel,
    DistanceBarrier,
    LinearModel,
    ModelPrior,
    SafetySpec,
    zoh_discretize,
)

__version__ = "0.1.0"

ENVIRONMENTS = {
    "LaneKeeping-v0": ("safe_envs.lane_keeping:LaneKeepingEnv", 200),
    "LinearExploration-v0": ("safe_envs.linear_exploration:LinearExplorationEnv", 200),
    "UrbanCrossing-v0": ("safe_envs.urban_crossing:UrbanCrossingEnv", 400),
    "MultiRobotSwap-v0": ("safe_envs.multi_robot_swap:MultiRobotSwapEnv", 400),
    "HighwayIntersection-v0": ("safe_envs.highway_intersection:HighwayIntersectionEnv", 65),
    "SafePendulum-v0": ("safe_envs.pendulum:make_safe_pendulum", 200),
    "UnicycleObstacles-v0": ("safe_envs.unicycle:UnicycleObstaclesEnv", 300),
}
"""Registered ids -> (entry point, max_episode_steps)."""

VECTOR_ENTRY_POINTS = {
    "LinearExploration-v0": "safe_envs.vector:LinearExplorationVectorEnv",
    "LaneKeeping-v0": "safe_envs.vector:LaneKeepingVectorEnv",
    "MultiRobotSwap-v0": "safe_envs.vector:MultiRobotSwapVectorEnv",
    "UrbanCrossing-v0": "safe_envs.vector:UrbanCrossingVectorEnv",
}
"""Ids with a native vector env (``gym.make_vec(id, n, vectorization_mode="vector_entry_point")``, one numpy
pass for every sub-env; :mod:`safe_envs.vector`)."""


def register_envs() -> None:
    """Register every env with Gymnasium; a no-op for ids already registered."""
    for env_id, (entry_point, max_steps) in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps,
                               vector_entry_point=VECTOR_ENTRY_POINTS.get(env_id))


register_envs()

__all__ = [
    "AffineBarrier",
    "Barrier",
    "ControlAffineModel",
    "DistanceBarrier",
    "ENVIRONMENTS",
    "VECTOR_ENTRY_POINTS",
    "LinearModel",
    "ModelPrior",
    "SafetySpec",
    "register_envs",
    "zoh_discretize",
]
