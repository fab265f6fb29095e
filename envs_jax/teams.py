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
  :meth:`TwoTeamEnv.opponent_params` reads them; the wrappers forward both;
  :meth:`TwoTeamEnv.against` gives the world with another opponent, and ``symmetric`` says whether
  one policy can play either team.

:class:`GridTeamsEnv` is the machinery of the hunting worlds on :mod:`envs_jax.grid`
(pursuit, tiger): the first team attacks the second on a walled square map with random
walls; a world names its config and teams, writes its bodies and rules and reuses the
constructor, the spawn, the end of a step and the team views.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import (
    ActionSpec,
    Array,
    Discrete,
    Env,
    Step,
    View,
    agent_range,
    build_config,
    check_int,
    draw_count,
    sample_actions,
)
from envs_jax.grid import Bodies, BodyType, Grid, Group, Outcome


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
    """Uniformly random legal actions of the team's action ``spec`` (None: discrete, legal under the mask)."""

    def __init__(self, spec: ActionSpec | None = None):
        self.spec = spec

    def act(self, key: Array, params: Any, view: View, world: Any) -> Any:
        if self.spec is None or isinstance(self.spec, Discrete):
            return uniform_legal(key, view.action_mask)
        return sample_actions(self.spec, key, view.active.shape[0], view.action_mask)


class ScriptedOpponent(Opponent):
    """A hand-written policy ``fn(key, view, world) -> actions`` provided by the world."""

    def __init__(self, fn: Callable, needs_obs: bool = True):
        self.fn = fn
        self.needs_obs = needs_obs

    def act(self, key: Array, params: Any, view: View, world: Any) -> Array:
        return self.fn(key, view, world)


class PolicyOpponent(Opponent):
    """A parameterised policy: ``apply_fn(params, obs, action_mask, key) -> actions`` (an int array, or a dict of a
    mixed spec's leaves: integer leaves as ``int32``, the others as ``float32``).

    ``params`` starts in ``state.opponent``; swap them with :meth:`TwoTeamEnv.with_opponent_params`.
    """

    needs_obs = True

    def __init__(self, apply_fn: Callable, params: Any):
        self.apply_fn = apply_fn
        self.params = params

    def act(self, key: Array, params: Any, view: View, world: Any) -> Any:
        out = self.apply_fn(params, view.obs, view.action_mask, key)
        if not isinstance(out, dict):
            return out.astype(jnp.int32)
        return {k: v.astype(jnp.int32 if jnp.issubdtype(v.dtype, jnp.integer) else jnp.float32) for k, v in out.items()}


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
    action_spec: ActionSpec | None = None  # None: Discrete(num_actions)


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
    opponent names to ``(team name, method name)`` of the world's scripted policies (team name None:
    it drives either team).
    """

    scripted: dict[str, tuple[str | None, str]] = {}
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
        own = [name for name, (t, _) in self.scripted.items() if t in (team, None)]
        if isinstance(opponent, Opponent):
            self.opponent = opponent
        elif opponent == "random":
            self.opponent = RandomOpponent(self.teams[self.opponent_index].action_spec)
        elif isinstance(opponent, str) and opponent in own:
            self.opponent = ScriptedOpponent(getattr(self, self.scripted[opponent][1]))
        elif isinstance(opponent, str) and opponent in self.scripted:
            raise ValueError(f"opponent {opponent!r} drives the {self.scripted[opponent][0]}, but the opponent"
                             f" team is the {team}")
        else:
            raise ValueError(f"opponent must be one of {['random', *own]} or an Opponent, got {opponent!r}")

    def against(self, opponent: str | Opponent) -> TwoTeamEnv:
        """A copy of this world whose other team follows ``opponent`` (a name, as the constructor's, or an
        :class:`Opponent`); this world is unchanged."""
        env = copy.copy(self)
        env._set_opponent(opponent)
        return env

    @property
    def symmetric(self) -> bool:
        """Whether the two teams have the same slots, observations and actions, so that one policy can play
        either side (self-play)."""
        a, b = self.teams
        return (a.n_max, a.obs_shape, a.obs_channels, a.num_actions, a.action_spec) == (
            b.n_max, b.obs_shape, b.obs_channels, b.num_actions, b.action_spec)

    def scripted_policy(self, name: str) -> Callable[[Array, Any], Any]:
        """The scripted policy ``name`` (of :attr:`scripted`, one written for either team) driving the learning
        team: ``fn(key, world) -> actions`` on a world state (``Match.world``), e.g. a demonstrator for behaviour
        cloning (:func:`jaxmarl_lab.demos.record_scripted`)."""
        either = [k for k, (t, _) in self.scripted.items() if t is None]
        if name not in either:
            raise ValueError(f"{self.name} has no scripted policy {name!r} for either team; it has {either}")
        method = getattr(self, self.scripted[name][1])

        def act(key: Array, world: Any) -> Any:
            return method(key, self.observe_team(world, self.learner_index), world, team=self.learner_index)

        return act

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


# ----------------------------------------------------------------------------- grid worlds
class GridTeamsEnv(TwoTeamEnv):
    """A two-team hunt on a walled square :class:`~envs_jax.grid.Grid`: the first team's bodies attack the second's.

    A subclass sets ``config`` (its config dataclass), ``state_type``, ``team_names`` and
    writes ``body_types(cfg)``, ``team_rewards(world, bodies, out)`` and ``observe_team`` (with
    :meth:`team_view`), plus ``check_config(cfg)`` for its own checks and, for walls other than
    the default random ones, ``max_walls(cfg)`` and ``draw_walls(key, map)``. The config has
    ``map_size``, ``walls`` (a fraction of the map, read by the default walls), ``max_steps``, ``opponent``,
    ``learner_team``, the first team's slots ``n_max`` and count ``n_<first>``, the second
    team's slots ``n_max_<second>`` and count ``n_<second>`` (None: ``n_max`` slots and as
    many as the first team). The state (``state_type``) has the fields ``bodies``,
    ``n_<first>``, ``n_<second>`` (the episode's drawn counts) and ``t`` (steps so far).
    """

    config: type
    state_type: type
    team_names: tuple[str, str]
    int_options: tuple[tuple[str, int], ...] = (("map_size", 3), ("n_max", 1), ("max_steps", 1))
    grid: Grid
    team_slots: tuple[slice, slice]  # each team's slots in the grid's
    same_counts: bool  # the second team has as many agents as the first
    n_walls: int

    def __init__(self, **overrides: Any):
        cfg = build_config(self.config, overrides, self.name)
        first, second = self.team_names
        for f, lo in self.int_options:
            check_int(f, getattr(cfg, f), lo)
        slots_name, count_0, count_1 = f"n_max_{second}", getattr(cfg, f"n_{first}"), getattr(cfg, f"n_{second}")
        if getattr(cfg, slots_name) is not None:
            check_int(slots_name, getattr(cfg, slots_name), 1)
        n_second = cfg.n_max if getattr(cfg, slots_name) is None else getattr(cfg, slots_name)
        range_0 = agent_range(f"n_{first}", count_0, cfg.n_max)
        range_1 = range_0 if count_1 is None else agent_range(f"n_{second}", count_1, n_second)
        if count_1 is None and range_0[1] > n_second:
            raise ValueError(f"n_{first}={count_0!r} needs as many {second} but {slots_name}={n_second}")
        self.n_walls = self.max_walls(cfg)
        self.check_config(cfg)
        body_0, body_1 = self.body_types(cfg)
        interior = (cfg.map_size - 2) ** 2
        need = cfg.n_max * body_0.width**2 + n_second * body_1.width**2 + self.n_walls
        if need > interior / 2:
            raise ValueError(
                f"map_size={cfg.map_size} too small: bodies and walls need {need:.0f} cells,"
                f" more than half of the {interior} interior cells"
            )
        self.cfg = cfg
        self.grid = Grid(cfg.map_size, cfg.map_size, (Group(body_0, 0, cfg.n_max), Group(body_1, cfg.n_max, n_second)),
                         can_attack=((False, True), (False, False)))
        self.team_slots = (slice(0, cfg.n_max), slice(cfg.n_max, None))
        self.same_counts = count_1 is None
        self.obs_scale = 1 / 255
        self.max_steps = cfg.max_steps
        self.pos_extent = float(cfg.map_size - 1)
        channels = self.grid.channel_names()
        teams = tuple(Team(name, grp.size, (grp.body.view_side, grp.body.view_side, len(channels)),
                           grp.body.num_actions, rng, channels)
                      for name, grp, rng in zip(self.team_names, self.grid.groups, (range_0, range_1), strict=True))
        self._set_teams(teams, cfg.learner_team, cfg.opponent)

    # --- to implement -----------------------------------------------------------
    def body_types(self, cfg: Any) -> tuple[BodyType, BodyType]:
        """The two teams' body types (the hunters first)."""
        raise NotImplementedError

    def check_config(self, cfg: Any) -> None:
        """The world's own checks of ``cfg`` (after the shared ones, before the bodies are made)."""

    def team_rewards(self, world: Any, bodies: Bodies, out: Outcome) -> tuple[Array, Array, dict]:
        """Both teams' per-slot rewards and the step's ``info`` from a step from ``world`` to ``bodies``, with the
        engine's ``out``come of it."""
        raise NotImplementedError

    def max_walls(self, cfg: Any) -> int:
        """The most wall cells ``draw_walls`` adds (checked; what the map is sized by): the ``walls`` fraction."""
        if not 0 <= cfg.walls < 1:
            raise ValueError(f"walls must be a fraction in [0, 1), got {cfg.walls}")
        return int(round(cfg.walls * cfg.map_size**2))

    def draw_walls(self, key: Array, m: Array) -> tuple[Array, dict]:
        """An episode's map ``m`` with its walls added, and the state fields they add (none): ``n_walls``
        uniformly random interior cells, duplicates possible."""
        return self.grid.add_walls(m, self.grid.random_walls(key, self.n_walls)), {}

    # --- the shared rules ---------------------------------------------------------
    def init_world(self, key: Array) -> Any:
        """Draw both teams' counts, the random walls and the bodies (at full hp) of an episode."""
        k_n0, k_n1, k_walls, k_spawn = jax.random.split(key, 4)
        team_0, team_1 = self.teams
        n_0 = draw_count(k_n0, *team_0.agent_range)
        n_1 = n_0 if self.same_counts else draw_count(k_n1, *team_1.agent_range)
        g = self.grid
        group_0, group_1 = g.groups
        slots = jnp.arange(g.n)
        active = jnp.where(slots < group_0.stop, slots < n_0, slots - group_1.start < n_1)
        m, fields = self.draw_walls(k_walls, jnp.asarray(g.base_map()))
        m, pos, placed = g.place(k_spawn, m, active)  # a body that fits nowhere sits the episode out
        bodies = Bodies(map=m, pos=pos, hp=jnp.asarray(g.tables["max_hp"]), alive=placed)
        counts = {f"n_{team_0.name}": n_0, f"n_{team_1.name}": n_1}
        return self.state_type(bodies=bodies, **counts, **fields, t=jnp.zeros((), jnp.int32))

    def transition_teams(self, key: Array, world: Any, actions_0: Array, actions_1: Array) -> tuple[Any, TeamStep]:
        """One engine step; rewards (from ``team_rewards``) are zeroed for slots that did not act."""
        bodies, out = self.grid.step(world.bodies, jnp.concatenate([actions_0, actions_1]))
        *rewards, info = self.team_rewards(world, bodies, out)
        acted = world.bodies.alive
        rewards = tuple(jnp.where(acted[s], r, 0.0).astype(jnp.float32)
                        for s, r in zip(self.team_slots, rewards, strict=True))
        t = world.t + 1
        no_team_left = ~bodies.alive[self.team_slots[0]].any() | ~bodies.alive[self.team_slots[1]].any()
        step = TeamStep(rewards=rewards, terminated=no_team_left, truncated=(t >= self.max_steps) & ~no_team_left,
                        info=info)
        return world.replace(bodies=bodies, t=t), step

    def team_view(self, bodies: Bodies, team: int, with_obs: bool = True, state: Array | None = None) -> View:
        """Team ``team``'s view: its live slots act, the others may only stay."""
        g = self.grid
        grp = g.groups[team]
        active = bodies.alive[grp.start: grp.stop]
        mask = jnp.zeros((grp.size, grp.body.num_actions), bool).at[:, grp.body.noop].set(True)
        mask = mask | active[:, None]
        obs = g.view(bodies, team) if with_obs else None
        return View(obs=obs, active=active, action_mask=mask, state=state, pos=g.positions(bodies, team))

    def away_from_others(self, obs: Array) -> tuple[Array, Array]:
        """Views ``[n, V, V, C]`` -> the step ``[n, 2]`` away from the centroid of the other team in view, its count."""
        side = obs.shape[1]
        c = (side - 1) // 2
        ys, xs = jnp.meshgrid(jnp.arange(side) - c, jnp.arange(side) - c, indexing="ij")
        other = obs[..., self.channel("other_presence")] > 0
        cnt = other.sum((1, 2))
        away = -jnp.stack([(other * xs).sum((1, 2)), (other * ys).sum((1, 2))], -1) / jnp.maximum(cnt, 1)[:, None]
        return away, cnt

    def flee(self, key: Array, view: View, world: Any) -> Array:
        """A scripted policy for the second team (``scripted = {"flee": (its name, "flee")}``): step away from
        the centroid of the first team's bodies in view, never into a cell seen to be taken (a random free
        move, "stay" included, when none is in view)."""
        body = self.grid.groups[1].body
        obs = view.obs  # [n, V, V, C], the second team's views: the other team is the first
        away, cnt = self.away_from_others(obs)
        c = (obs.shape[1] - 1) // 2
        taken = (obs[..., self.channel("wall")] | obs[..., self.channel("own_presence")]
                 | obs[..., self.channel("other_presence")]) > 0  # [n, V, V]
        free = []
        for dx, dy in body.moves.tolist():  # a move to a cell outside the view is not checked
            seen = (dx or dy) and abs(dx) <= c and abs(dy) <= c
            free.append(~taken[:, c + dy, c + dx] if seen else jnp.ones(obs.shape[0], bool))
        free = jnp.stack(free, -1)  # [n, M]
        score = away @ jnp.asarray(body.moves, jnp.float32).T  # [n, M]
        noise = jax.random.uniform(key, score.shape) * 1e-3
        greedy = jnp.argmax(jnp.where(free, score + noise, -jnp.inf), axis=-1)
        rand = uniform_legal(jax.random.fold_in(key, 1), free)
        return jnp.where(cnt > 0, greedy, rand).astype(jnp.int32)


class GridAgentsEnv(Env):
    """A cooperative grid world with one team of agents on a walled square :class:`~envs_jax.grid.Grid`.

    A subclass calls :meth:`set_grid` from its ``__init__`` (after its own checks) and builds its
    ``observe`` on :meth:`agents_view`. The config has ``map_size``, ``n_max`` and ``max_steps``.
    """

    def set_grid(self, cfg: Any, body: BodyType, state_extra: int = 0, kinds: tuple[str, ...] = (),
                 capacity: int = 1) -> None:
        """The grid of ``n_max`` bodies of type ``body`` (at most ``capacity`` per cell) and the spaces: views of
        the engine's channels, a global state of ``(x, y, active)`` per slot and ``state_extra`` entries more."""
        self.cfg = cfg
        self.grid = Grid(cfg.map_size, cfg.map_size, (Group(body, 0, cfg.n_max),), kinds=kinds, capacity=capacity)
        self.n_max = cfg.n_max
        self.num_actions = body.num_actions
        self.noop = body.noop
        self.obs_channels = self.grid.channel_names()
        self.obs_shape = (body.view_side, body.view_side, len(self.obs_channels))
        self.obs_scale = 1 / 255
        self.state_shape = (3 * cfg.n_max + state_extra,)
        self.max_steps = cfg.max_steps
        self.pos_extent = float(cfg.map_size - 1)

    def agents_view(self, bodies: Bodies, *extra: Array, obs: Array | None = None) -> View:
        """The agents' views (the engine's, or ``obs``); live slots act, the others may only stay. The global
        state: per slot ``(x, y, active)`` over ``map_size - 1`` (zero for an inactive slot), then ``extra``
        flattened."""
        g = self.grid
        active = bodies.alive
        pos = g.positions(bodies, 0)
        slots = jnp.concatenate([pos, active[:, None].astype(jnp.float32)], -1).reshape(-1)
        state = jnp.concatenate([slots, *(jnp.asarray(x, jnp.float32).reshape(-1) for x in extra)])
        mask = jnp.zeros((g.n, self.num_actions), bool).at[:, self.noop].set(True) | active[:, None]
        return View(obs=g.view(bodies, 0) if obs is None else obs, active=active, action_mask=mask, state=state,
                    pos=pos)

