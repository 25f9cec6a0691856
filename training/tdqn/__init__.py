"""Template-DQN: the network, a replay buffer and schedules shared by every household agent."""

from vias.training.tdqn.model import NEG, TDQN, make_tdqn, masked_q
from vias.training.tdqn.replay import ReplayBuffer
from vias.training.tdqn.schedules import beta_schedule, linear_schedule

__all__ = ["NEG", "TDQN", "ReplayBuffer", "beta_schedule", "linear_schedule", "make_tdqn", "masked_q"]
