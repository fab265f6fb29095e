"""Two-team worlds: one team learns, the other follows an opponent.

A two-team world subclasses :class:`TwoTeamEnv`, describes both teams with :class:`Team`
(slots, observation shape and channels, action count, agent-count range) and writes three
pure methods that cover both teams:

* ``init_world(key) -> world``: draw an episode;
* ``transition_teams(key, world, actions_0, actions_1) -> (world, TeamStep)``: one step
  from both teams' actions (team 0's first), with each team's per-slot rewards;
* ``observe_team(world, team, with_obs=True) -> View``: one team's view (``obs`` is None
  when ``with_obs`` is False).

Rules of the mechanism:

* the constructor option ``learner_team`` (a team name) picks the team that is the agent
  axis: its :class:`Team` gives the protocol's ``n_max``, ``obs_shape``, ``num_actions``,
  ``agent_range`` and ``obs_channels``, its view the observation and its rewards the
  time step's; the world's ``info`` is the same whichever team learns;
* the other team follows an :class:`Opponent`: ``"random"`` (uniformly random legal
  actions), a scripted policy of the world by name (``scripted`` maps the name to the
  team it can drive and the method ``fn(key, view, world) -> actions``), or any
  :class:`Opponent` such as :class:`PolicyOpponent` ``(apply_fn, params)``;
* each step splits its key into the opponent's key and the world's, in that order; the
  opponent sees its team's view of the state before the step (without observations
  when it does not need them);
* the state is a :class:`Match`: the world and the opponent's parameters, which survive
  automatic resets. :meth:`TwoTeamEnv.with_opponent_params` swaps them (self-play) and
  :meth:`TwoTeamEnv.opponent_params` reads them; the wrappers forward both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, Env, Step, View


# ----------------------------------------------------------------------------- opponents
class Opponent:
    """Chooses the actions of the non-learning team of a two-team world.

    ``params`` is the initial value of ``state.opponent``; it survives automatic resets
    and :meth:`TwoTeamEnv.with_opponent_params` replaces it (self-play).
    """

    needs_obs: bool = False
    params: Any = None

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        raise NotImplementedError


def uniform_legal(key: Array, mask: Array) -> Array:
    """One uniformly random legal action per row of ``mask [n, A]`` (one uniform per row)."""
    count = mask.sum(-1)
    k = (jax.random.uniform(key, count.shape) * count).astype(jnp.int32)
    seen, idx = jnp.zeros_like(k), jnp.zeros_like(k)
    for a in range(mask.shape[-1]):  # idx counts the actions before the k-th legal one (one fused loop on CPU,
        seen = seen + mask[:, a]  # where cumsum and argmax over the short action axis cost 3x as much)
        idx = idx + (seen <= k)
    return idx


class RandomOpponent(Opponent):
    """Uniformly random legal actions."""

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return uniform_legal(key, view.action_mask)


class ScriptedOpponent(Opponent):
    """A hand-written policy ``fn(key, view, world) -> actions`` provided by the world."""

    def __init__(self, fn: Callable, needs_obs: bool = True):
        self.fn = fn
        self.needs_obs = needs_obs

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return self.fn(key, view, world)


class PolicyOpponent(Opponent):
    """A parameterised policy: ``apply_fn(params, obs, action_mask, key) -> actions``.

    ``params`` starts in ``state.opponent``; swap them with :meth:`TwoTeamEnv.with_opponent_params`.
    """

    needs_obs = True

    def __init__(self, apply_fn: Callable, params: Any):
        self.apply_fn = apply_fn
        self.params = params

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return self.apply_fn(params, view.obs, view.action_mask, key).astype(jnp.int32)


# ----------------------------------------------------------------------------- teams
@dataclass(frozen=True)
class Team:
    """Static description of one team: what its agents see and do."""

    name: str
    n_max: int  # slots
    obs_shape: tuple[int, ...]
    num_actions: int
    agent_range: tuple[int, int]  # active agents at the start of an episode
    obs_channels: tuple[str, ...] = ()


@struct.dataclass
class TeamStep:
    """The outcome of one step of a two-team world (``transition_teams``)."""

    rewards: tuple[Array, Array]  # per team, float32 [that team's n_max]
    terminated: Array
    truncated: Array
    info: dict


@struct.dataclass
class Match:
    """State of a two-team world: the world itself and the opponent's parameters."""

    world: Any
    opponent: Any


class TwoTeamEnv(Env):
    """A two-team world seen from its learning team; the other team follows ``opponent``.

    Subclasses call :meth:`_set_teams` in their constructor and implement ``init_world``,
    ``transition_teams`` and ``observe_team`` (see the module docstring). ``scripted`` maps
    opponent names to ``(team name, method name)`` of the world's scripted policies.
    """

    scripted: dict[str, tuple[str, str]] = {}
    teams: tuple[Team, Team]
    learner_index: int  # the learning team's index in ``teams`` (0 or 1)
    opponent_index: int

    def _set_teams(self, teams: tuple[Team, Team], learner_team: str, opponent: str | Opponent) -> None:
        """Set the protocol's spaces from the team named ``learner_team``; the other follows ``opponent``."""
        names = [t.name for t in teams]
        if len(teams) != 2 or len(set(names)) != 2:
            raise ValueError(f"a two-team world needs two teams with distinct names, got {names}")
        if learner_team not in names:
            raise ValueError(f"learner_team must be one of {names}, got {learner_team!r}")
        self.teams = tuple(teams)
        self.learner_index = names.index(learner_team)
        self.opponent_index = 1 - self.learner_index
        team = self.teams[self.learner_index]
        self.n_max, self.obs_shape, self.num_actions = team.n_max, team.obs_shape, team.num_actions
        self.agent_range, self.obs_channels = team.agent_range, team.obs_channels
        self._set_opponent(opponent)

    @property
    def learner_team(self) -> str:
        """Name of the learning team."""
        return self.teams[self.learner_index].name

    def _set_opponent(self, opponent: str | Opponent) -> None:
        team = self.teams[self.opponent_index].name
        own = [name for name, (t, _) in self.scripted.items() if t == team]
        if isinstance(opponent, Opponent):
            self.opponent = opponent
        elif opponent == "random":
            self.opponent = RandomOpponent()
        elif isinstance(opponent, str) and opponent in own:
            self.opponent = ScriptedOpponent(getattr(self, self.scripted[opponent][1]))
        elif isinstance(opponent, str) and opponent in self.scripted:
            raise ValueError(f"opponent {opponent!r} drives the {self.scripted[opponent][0]}, but the opponent"
                             f" team is the {team}")
        else:
            raise ValueError(f"opponent must be one of {['random', *own]} or an Opponent, got {opponent!r}")

    # --- to implement -----------------------------------------------------------
    def init_world(self, key: Array) -> Any:
        raise NotImplementedError

    def transition_teams(self, key: Array, world: Any, actions_0: Array, actions_1: Array) -> tuple[Any, TeamStep]:
        raise NotImplementedError

    def observe_team(self, world: Any, team: int, with_obs: bool = True) -> View:
        raise NotImplementedError

    # --- the protocol -----------------------------------------------------------
    def init_state(self, key: Array) -> Match:
        return Match(world=self.init_world(key), opponent=self.opponent.params)

    def transition(self, key: Array, state: Match, actions: Array) -> tuple[Match, Step]:
        k_opp, k_step = jax.random.split(key)
        view = self.observe_team(state.world, self.opponent_index, with_obs=self.opponent.needs_obs)
        opp = self.opponent.act(k_opp, state.opponent, view, state.world)
        both = (actions, opp) if self.learner_index == 0 else (opp, actions)
        world, out = self.transition_teams(k_step, state.world, *both)
        step = Step(reward=out.rewards[self.learner_index], terminated=out.terminated, truncated=out.truncated,
                    info=out.info)
        return state.replace(world=world), step

    def observe(self, state: Match) -> View:
        return self.observe_team(state.world, self.learner_index)

    def carry_over(self, old: Match, new: Match) -> Match:
        return new.replace(opponent=old.opponent)

    # --- self-play ----------------------------------------------------------------
    def opponent_params(self, state: Match) -> Any:
        """The opponent's parameters in ``state``."""
        return state.opponent

    def with_opponent_params(self, state: Match, params: Any) -> Match:
        """``state`` with the opponent's parameters replaced by ``params`` (kept across automatic resets).

        ``params`` must have the pytree structure of the current ones; for a batch of states,
        call it under the same ``vmap`` as ``step`` or give ``params`` the batch axis.
        """
        want, got = jax.tree.structure(state.opponent), jax.tree.structure(params)
        if want != got:
            raise ValueError(f"opponent params must have the structure {want}, got {got}")
        return state.replace(opponent=params)
