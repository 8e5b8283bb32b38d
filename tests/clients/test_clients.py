"""One short training per RL library on the same env, bare and shielded (the ``clients`` extra; slow tier).

Each test trains the library's own PPO on ``LinearExploration-v0`` for a few thousand steps and counts the
env's ``info["violation"]`` on every step the library executed, read below the library (a counting wrapper on
the env, or the vector env's masked infos): the bare training violates, the shielded one never does. The
counts are the simulator's, not the library's logs. What each library needs is in ``docs/clients.md``.
"""

from __future__ import annotations

import doctest
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401  (registers the envs)
from shields import CBFShield, VectorCBFShield

pytestmark = pytest.mark.slow

ENV_ID = "LinearExploration-v0"
STEPS = 2048


class CountViolations(gym.Wrapper):
    """Counts the steps executed through it and the env's violating ones (the class holds the totals, so envs a
    library builds from a factory add to the same count)."""

    steps = 0
    violations = 0

    def step(self, action):
        out = super().step(action)
        CountViolations.steps += 1
        CountViolations.violations += bool(out[4]["violation"])
        return out

    @classmethod
    def start(cls) -> None:
        cls.steps = cls.violations = 0


def make_env(shielded: bool) -> gym.Env:
    env = gym.make(ENV_ID)
    return CountViolations(CBFShield(env) if shielded else env)


def assert_bare_violates_and_shield_holds(train) -> None:
    """``train(shielded)`` runs one training; the bare one must violate and the shielded one must not."""
    counts = {}
    for shielded in (False, True):
        CountViolations.start()
        train(shielded)
        counts[shielded] = (CountViolations.violations, CountViolations.steps)
    print(f"violations / steps: bare {counts[False]}, shielded {counts[True]}")  # docs/clients.md's table
    (bare, bare_steps), (held, held_steps) = counts[False], counts[True]
    assert bare_steps >= STEPS and held_steps >= STEPS, counts
    assert bare > 0, f"the bare training never violated: the test could not fail ({counts})"
    assert held == 0, f"the shielded training violated on {held} of {held_steps} steps"


def test_stable_baselines3():
    from stable_baselines3 import PPO

    def train(shielded):
        PPO("MlpPolicy", make_env(shielded), n_steps=512, batch_size=128, seed=0, device="cpu").learn(STEPS)

    assert_bare_violates_and_shield_holds(train)


def test_skrl(tmp_path):
    pytest.importorskip("skrl", reason="the clients extra: pip install -e '.[clients]'")
    import torch
    from skrl.agents.torch import ExperimentCfg
    from skrl.agents.torch.ppo import PPO, PPO_CFG
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.models.torch import DeterministicMixin, GaussianMixin, Model
    from skrl.trainers.torch import SequentialTrainer

    class Policy(GaussianMixin, Model):
        def __init__(self, observation_space, action_space, device):
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            GaussianMixin.__init__(self, clip_actions=True)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(),
                                           torch.nn.Linear(64, self.num_actions))
            self.log_std = torch.nn.Parameter(torch.zeros(self.num_actions))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {"log_std": self.log_std}

    class Value(DeterministicMixin, Model):
        def __init__(self, observation_space, action_space, device):
            Model.__init__(self, observation_space=observation_space, action_space=action_space, device=device)
            DeterministicMixin.__init__(self)
            self.net = torch.nn.Sequential(torch.nn.Linear(self.num_observations, 64), torch.nn.Tanh(),
                                           torch.nn.Linear(64, 1))

        def compute(self, inputs, role=""):
            return self.net(inputs["observations"]), {}

    def train(shielded):
        torch.manual_seed(0)
        env = wrap_env(make_env(shielded), wrapper="gymnasium", verbose=False)
        models = {"policy": Policy(env.observation_space, env.action_space, env.device),
                  "value": Value(env.observation_space, env.action_space, env.device)}
        agent = PPO(models=models, memory=RandomMemory(memory_size=256, num_envs=env.num_envs, device=env.device),
                    observation_space=env.observation_space, action_space=env.action_space, device=env.device,
                    cfg=PPO_CFG(rollouts=256, learning_epochs=4, mini_batches=4,
                                # its TensorBoard log and checkpoints in the test's directory, not the working one
                                experiment=ExperimentCfg(directory=str(tmp_path), write_interval=0,
                                                         checkpoint_interval=0)))
        SequentialTrainer(env=env, agents=agent, cfg={"timesteps": STEPS, "headless": True, "disable_progressbar": True,
                                                      "close_environment_at_exit": False}).train()

    assert_bare_violates_and_shield_holds(train)


def test_skrl_on_the_vector_shield():
    """skrl's ``wrap_env`` takes :class:`VectorCBFShield` (a gymnasium ``VectorWrapper``) as a vector env."""
    pytest.importorskip("skrl", reason="the clients extra: pip install -e '.[clients]'")
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    counts = {}
    for shielded in (False, True):
        envs = gym.make_vec(ENV_ID, 4, vectorization_mode="vector_entry_point")
        wrapped = wrap_env(VectorCBFShield(envs) if shielded else envs, wrapper="gymnasium", verbose=False)
        wrapped.reset()
        violations = 0
        for _ in range(300):  # the largest action, held
            _, _, _, _, info = wrapped.step(torch.full((4, 1), 5.0))
            violations += int(np.sum(info["violation"] & info["_violation"]))
            assert ("shield" in info) == shielded and wrapped.num_envs == 4
        counts[shielded] = violations
    assert counts[False] > 0 and counts[True] == 0, counts


def test_tianshou():
    pytest.importorskip("tianshou", reason="the clients extra: pip install -e '.[clients]'")
    import torch
    from tianshou.algorithm.modelfree.ppo import PPO
    from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv
    from tianshou.trainer import OnPolicyTrainerParams
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic

    def train(shielded):
        torch.manual_seed(0)
        # tianshou's Collector needs len(env): its own vector env of per-env shields, not a gymnasium vector env
        envs = DummyVectorEnv([lambda: make_env(shielded) for _ in range(2)])
        space = envs.get_env_attr("action_space")[0]
        observations = envs.get_env_attr("observation_space")[0].shape[0]
        actor = ContinuousActorProbabilistic(preprocess_net=Net(state_shape=observations, hidden_sizes=(64,)),
                                             action_shape=space.shape, unbounded=True)
        critic = ContinuousCritic(preprocess_net=Net(state_shape=observations, hidden_sizes=(64,)))
        policy = ProbabilisticActorPolicy(actor=actor, action_space=space,
                                          dist_fn=lambda parameters: torch.distributions.Independent(
                                              torch.distributions.Normal(*parameters), 1))
        algorithm = PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=3e-4))
        collector = Collector(algorithm, envs, VectorReplayBuffer(STEPS, len(envs)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # its note on the actor's own action bound
            algorithm.run_training(OnPolicyTrainerParams(
                training_collector=collector, max_epochs=2, epoch_num_steps=STEPS // 2,
                collection_step_num_env_steps=512, update_step_num_repetitions=2, batch_size=128,
                test_step_num_episodes=0, show_progress=False))

    assert_bare_violates_and_shield_holds(train)


def _torchrl_ppo(env, frames: int) -> dict[str, int]:
    """torchrl's PPO (``Collector``, ``ClipPPOLoss``, ``GAE``) on a torchrl env; the violation and report counts
    of the collected frames, read from the tensordicts the project's reader fills."""
    import torch
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.collectors import Collector
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    torch.manual_seed(0)
    observations, actions = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    network = torch.nn.Sequential(torch.nn.Linear(observations, 64), torch.nn.Tanh(),
                                  torch.nn.Linear(64, 2 * actions), NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(network, ["observation"], ["loc", "scale"]), spec=env.action_spec,
                               in_keys=["loc", "scale"], distribution_class=TanhNormal,
                               distribution_kwargs={"low": env.action_spec.space.low,
                                                    "high": env.action_spec.space.high},
                               return_log_prob=True)
    critic = ValueOperator(torch.nn.Sequential(torch.nn.Linear(observations, 64), torch.nn.Tanh(),
                                               torch.nn.Linear(64, 1)), in_keys=["observation"])
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    loss = ClipPPOLoss(actor, critic)
    optimizer = torch.optim.Adam(loss.parameters(), 3e-4)
    collector = Collector(env, actor, frames_per_batch=1024, total_frames=frames,
                          auto_register_policy_transforms=False)
    counts = {"frames": 0, "violations": 0, "reported": 0}
    for batch in collector:
        counts["frames"] += batch.numel()
        counts["violations"] += int(batch["next", "violation"].sum())
        counts["reported"] += int(batch["next", "shield", "reported"].sum())
        with torch.no_grad():
            advantage(batch)
        data = batch.reshape(-1)
        for _ in range(4):
            for index in torch.randperm(data.numel()).split(256):
                out = loss(data[index])
                optimizer.zero_grad()
                (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
                optimizer.step()
    collector.shutdown()
    return counts


def test_torchrl_ppo_with_the_project_reader():
    pytest.importorskip("torchrl", reason="the clients extra: pip install -e '.[clients]'")
    from shields.integrations.torchrl import torchrl_env

    bare = _torchrl_ppo(torchrl_env(gym.make(ENV_ID)), 4096)
    held = _torchrl_ppo(torchrl_env(CBFShield(gym.make(ENV_ID))), 4096)
    print(f"torchrl: bare {bare}, shielded {held}")  # docs/clients.md's table
    assert bare["frames"] == held["frames"] == 4096
    assert bare["violations"] > 0 and bare["reported"] == 0, bare
    assert held["violations"] == 0 and held["reported"] == 4096, held


def test_torchrl_on_the_vector_shield():
    """A vector env goes to torchrl in the DISABLED autoreset mode; the vector shield honours its partial resets."""
    pytest.importorskip("torchrl", reason="the clients extra: pip install -e '.[clients]'")
    from torchrl.envs.utils import check_env_specs

    from shields.integrations.torchrl import torchrl_env

    def vector(mode):
        return gym.make_vec(ENV_ID, 4, vectorization_mode="vector_entry_point", autoreset_mode=mode)

    disabled = gym.vector.AutoresetMode.DISABLED
    with pytest.raises(ValueError, match="autoreset_mode"):
        torchrl_env(VectorCBFShield(vector(gym.vector.AutoresetMode.NEXT_STEP)))
    bare, held = torchrl_env(vector(disabled), h_size=4), torchrl_env(VectorCBFShield(vector(disabled)), h_size=4)
    check_env_specs(held)
    counts = {}
    for name, env in (("bare", bare), ("held", held)):
        env.set_seed(0)
        rollout = env.rollout(400, break_when_any_done=False)  # random actions; torchrl resets ended sub-envs
        counts[name] = (int(rollout["next", "violation"].sum()), int(rollout["next", "done"].sum()),
                        bool(rollout["next", "shield", "reported"].all()))
        h = rollout["next", "h"].numpy()
        assert ((h.min(axis=-1) < 0) == rollout["next", "violation"].numpy()).all()  # the reader's h is the env's
    assert counts["bare"][0] > 0 and counts["bare"][1] > 0 and not counts["bare"][2], counts
    assert counts["held"][0] == 0 and counts["held"][2], counts


def test_torchrl_reader_doctest():
    pytest.importorskip("torchrl", reason="the clients extra: pip install -e '.[clients]'")
    from shields.integrations import torchrl as reader

    assert doctest.testmod(reader).failed == 0


def test_cleanrl_style_loop_on_the_vector_shield():
    """A CleanRL-style PPO loop over ``gym.make_vec(..., vectorization_mode="vector_entry_point")``, counting the
    violations in the vector infos under their masks."""
    import torch

    def train(shielded):
        torch.manual_seed(0)
        envs = gym.make_vec(ENV_ID, 8, vectorization_mode="vector_entry_point")
        envs = VectorCBFShield(envs) if shielded else envs
        envs = gym.wrappers.vector.RecordEpisodeStatistics(envs)
        observations, actions = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        mean = torch.nn.Sequential(torch.nn.Linear(observations, 64), torch.nn.Tanh(), torch.nn.Linear(64, actions))
        value = torch.nn.Sequential(torch.nn.Linear(observations, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
        log_std = torch.nn.Parameter(torch.zeros(actions))
        optimizer = torch.optim.Adam([*mean.parameters(), *value.parameters(), log_std], 3e-4)
        low, high = envs.single_action_space.low, envs.single_action_space.high
        obs, _ = envs.reset(seed=0)
        counted = {"steps": 0, "violations": 0, "shielded": 0}
        horizon = 64
        for _ in range(STEPS // (horizon * envs.num_envs) + 1):
            batch_obs, batch_actions, batch_log_probs, rewards, dones, values = [], [], [], [], [], []
            for _ in range(horizon):
                state = torch.as_tensor(obs, dtype=torch.float32)
                with torch.no_grad():
                    distribution = torch.distributions.Normal(mean(state), log_std.exp())
                    action = distribution.sample()
                    batch_log_probs.append(distribution.log_prob(action).sum(-1))
                    values.append(value(state).squeeze(-1))
                obs, reward, terminated, truncated, info = envs.step(np.clip(action.numpy(), low, high))
                counted["steps"] += int(info["_violation"].sum())
                counted["violations"] += int((info["violation"] & info["_violation"]).sum())
                counted["shielded"] += int(info.get("_shield", np.zeros(1, dtype=bool)).sum())
                batch_obs.append(state)
                batch_actions.append(action)
                rewards.append(torch.as_tensor(reward, dtype=torch.float32))
                dones.append(torch.as_tensor(terminated | truncated, dtype=torch.float32))
            returns, running = [], value(torch.as_tensor(obs, dtype=torch.float32)).squeeze(-1).detach()
            for reward, done in zip(reversed(rewards), reversed(dones)):
                running = reward + 0.99 * running * (1 - done)
                returns.append(running)
            returns_t = torch.stack(returns[::-1]).reshape(-1)
            advantages = returns_t - torch.stack(values).reshape(-1)
            states, taken = torch.stack(batch_obs).reshape(-1, observations), torch.stack(batch_actions).reshape(-1, 1)
            old_log_probs = torch.stack(batch_log_probs).reshape(-1)
            for _ in range(4):
                log_probs = torch.distributions.Normal(mean(states), log_std.exp()).log_prob(taken).sum(-1)
                ratio = (log_probs - old_log_probs).exp()
                policy_loss = -torch.min(ratio * advantages, ratio.clamp(0.8, 1.2) * advantages).mean()
                value_loss = (value(states).squeeze(-1) - returns_t).pow(2).mean()
                optimizer.zero_grad()
                (policy_loss + 0.5 * value_loss).backward()
                optimizer.step()
        envs.close()
        CountViolations.steps += counted["steps"]
        CountViolations.violations += counted["violations"]
        assert (counted["shielded"] > 0) == shielded

    assert_bare_violates_and_shield_holds(train)
