"""Losses: masked behaviour cloning for in-context post-training."""
from talker_rl.objectives._bc import MaskedBCLoss

__all__ = ["MaskedBCLoss"]
