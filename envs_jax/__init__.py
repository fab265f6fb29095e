"""Pure-JAX multi-agent environments with a variable number of agents (masks)."""

from envs_jax.core import Env, Step, TimeStep, View
from envs_jax.registry import list_envs, make, register
from envs_jax.teams import Opponent, PolicyOpponent, RandomOpponent, ScriptedOpponent, Team, TwoTeamEnv
from envs_jax.wrappers import AutoReset, EpisodeStats

__all__ = ["Env", "Step", "TimeStep", "View", "make", "list_envs", "register", "AutoReset", "EpisodeStats",
           "Opponent", "PolicyOpponent", "RandomOpponent", "ScriptedOpponent", "Team", "TwoTeamEnv"]
