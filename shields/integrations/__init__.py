"""The shields in other libraries: stable-baselines3 (:mod:`~shields.integrations.sb3_vec_env`,
:mod:`~shields.integrations.callbacks`, :mod:`~shields.integrations.training_modes`), PettingZoo
(:mod:`~shields.integrations.pettingzoo`) and torchrl (:mod:`~shields.integrations.torchrl`, the info reader).
Each module imports its library, so import it only where it is installed; ``from shields import ...`` loads them
lazily."""
