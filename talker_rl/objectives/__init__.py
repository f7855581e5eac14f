"""Losses: masked behaviour cloning for in-context post-training, GRPO for the RL stage."""
from talker_rl.objectives import functional
from talker_rl.objectives._bc import MaskedBCLoss
from talker_rl.objectives._grpo import GroupRelativeAdvantage, GRPOLoss

__all__ = ["MaskedBCLoss", "GRPOLoss", "GroupRelativeAdvantage", "functional"]
