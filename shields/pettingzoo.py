"""The PettingZoo shields, at their former path: :mod:`shields.integrations.pettingzoo`."""

from shields.integrations.pettingzoo import CBFParallelShield, InfoGapParallelShield, ParallelShield

__all__ = ["CBFParallelShield", "InfoGapParallelShield", "ParallelShield"]
