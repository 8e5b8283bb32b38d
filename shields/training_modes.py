"""The training modes, at their former path: :mod:`shields.integrations.training_modes`."""

from shields.integrations.training_modes import SHIELD_MODES, ExecutedActionCallback

__all__ = ["SHIELD_MODES", "ExecutedActionCallback"]
