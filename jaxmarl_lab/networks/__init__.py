"""Network pieces shared by the learners: torsos, agent Q-networks, mixers."""

from jaxmarl_lab.networks.agents import AgentQ, ManagerQ, PerAgentQ, RecurrentQ
from jaxmarl_lab.networks.mixers import QMixer, vdn_mix
from jaxmarl_lab.networks.torsos import CNN, MLP, make_torso

__all__ = ["AgentQ", "ManagerQ", "PerAgentQ", "RecurrentQ", "QMixer", "vdn_mix", "CNN", "MLP", "make_torso"]
