# rl-zoo3 hyperparameters for PPO on the package's envs, each under its shield (env_wrapper).
#   python -m rl_zoo3.train --algo ppo --env LaneKeeping-v0 --conf-file docs/zoo/ppo.yml --gym-packages safe_envs
#   python -m rl_zoo3.enjoy --algo ppo --env LaneKeeping-v0 --folder logs --gym-packages safe_envs --no-render
# rl-zoo3 applies env_wrapper above its Monitor, so the episode returns it logs are the env's own (no
# intervention penalty), and the shield is the outermost wrapper: the action it certifies is the one executed.
LaneKeeping-v0:
  policy: MlpPolicy
  n_timesteps: 20000
  n_envs: 4
  n_steps: 512
  batch_size: 256
  gamma: 0.99
  env_wrapper:
    - shields.CBFShield
LinearExploration-v0:
  policy: MlpPolicy
  n_timesteps: 20000
  n_envs: 4
  n_steps: 512
  batch_size: 256
  env_wrapper:
    - shields.ARCBFShield
