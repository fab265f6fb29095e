"""Cooperative Pursuit (GCTDE-UDAN paper, Sec. V-A; MAgent's ``pursuit`` config).

Wolves hunt sheep on a walled 100 x 100 map with about 1% random obstacle cells. Rules
per step:

* a wolf (2 x 2 body, view 5, attack range 2, speed 1) either moves to one of its 5
  cells (including "stay") or attacks one of the 8 cells around its body;
* every attack costs the wolf ``attack_penalty`` (-0.2); an attack that hits a sheep
  earns the wolf ``attack_reward`` (+1) and costs the sheep ``sheep_penalty`` (-1) -
  so a tag nets +0.8, as in MAgent. Wolves do no damage: sheep never die;
* sheep (1 x 1, view 4, speed 1.5, so 9 moves) are faster than wolves, so wolves must
  surround them; four 2 x 2 wolves can pin a sheep;
* the episode is truncated after ``max_steps`` (300) steps (it terminates if a team has
  no body on the map).

Teams (:mod:`envs_jax.teams`): by default the wolves learn (``learner_team="wolves"``):
they are the agent axis (``n_max`` slots, 13 actions, ``10 x 10 x 5`` views, rewards as
above) and the sheep follow ``opponent`` (``"random"``, the scripted ``"flee"``, or a
:class:`~envs_jax.teams.PolicyOpponent`). With ``learner_team="sheep"`` the sheep are the
agents (``n_max_sheep`` slots, 9 moves, ``9 x 9 x 5`` views, a reward of ``sheep_penalty``
per hit they take) and the wolves follow ``opponent`` (``"random"`` or a policy). Views
have the engine's channels (``obs_channels``: wall, own team's presence and hp, the other
team's presence and hp); positions are the eye cells over ``map_size - 1``
(``pos_extent``). The optimal return is not known.

Choices where the paper is silent: wolves are 2 x 2 as in MAgent's pursuit config
(the paper's Table I matches that config exactly and "four wolves can pin a sheep"
holds only for 2 x 2 wolves); there are as many sheep as wolves ("8-20 of each"),
drawn per episode; observations are the view only (no MAgent feature vector: the
learner adds agent ids or last actions if it wants them). There is no global state.
The engine's deviations from MAgent (simultaneous moves and attacks) are in
:mod:`envs_jax.grid`.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, View, agent_range, build_config, check_int, draw_count
from envs_jax.grid import Bodies, BodyType, Grid, Group
from envs_jax.teams import Opponent, Team, TeamStep, TwoTeamEnv


@dataclass(frozen=True)
class PursuitConfig:
    """Parameters of Cooperative Pursuit; the defaults are the paper's."""

    map_size: int = 100
    n_wolves: int | tuple[int, int] = (8, 20)
    n_sheep: int | tuple[int, int] | None = None  # None: as many as wolves
    n_max: int = 20  # wolf slots
    n_max_sheep: int | None = None  # sheep slots; None: n_max
    walls: float = 0.01  # fraction of the map made of random obstacle cells
    max_steps: int = 300
    wolf_width: int = 2
    wolf_view: float = 5.0
    wolf_attack: float = 2.0
    wolf_speed: float = 1.0
    attack_penalty: float = -0.2
    attack_reward: float = 1.0
    sheep_view: float = 4.0
    sheep_speed: float = 1.5
    sheep_penalty: float = -1.0
    opponent: str | Opponent = "random"  # drives the team that does not learn
    learner_team: str = "wolves"  # "wolves" | "sheep": the team seen as the agents


@struct.dataclass
class PursuitState:
    bodies: Bodies
    n_wolves: Array
    n_sheep: Array
    t: Array


class Pursuit(TwoTeamEnv):
    """Cooperative Pursuit; the agents are the ``learner_team`` (wolves by default), the others follow ``opponent``."""

    name = "pursuit"
    small = {"map_size": 20, "n_wolves": (2, 5), "n_max": 8}
    ends_early = False  # a team with no body left never happens: sheep do not die
    scripted = {"flee": ("sheep", "flee")}

    def __init__(self, **overrides):
        cfg = build_config(PursuitConfig, overrides, "pursuit")
        for f, lo in (("map_size", 3), ("n_max", 1), ("max_steps", 1), ("wolf_width", 1)):
            check_int(f, getattr(cfg, f), lo)
        if cfg.n_max_sheep is not None:
            check_int("n_max_sheep", cfg.n_max_sheep, 1)
        n_sheep_max = cfg.n_max if cfg.n_max_sheep is None else cfg.n_max_sheep
        wolf_range = agent_range("n_wolves", cfg.n_wolves, cfg.n_max)
        sheep_range = wolf_range if cfg.n_sheep is None else agent_range("n_sheep", cfg.n_sheep, n_sheep_max)
        if cfg.n_sheep is None and wolf_range[1] > n_sheep_max:
            raise ValueError(f"n_wolves={cfg.n_wolves!r} needs as many sheep but n_max_sheep={n_sheep_max}")
        if not 0 <= cfg.walls < 1:
            raise ValueError(f"walls must be a fraction in [0, 1), got {cfg.walls}")
        wolf = BodyType("wolf", width=cfg.wolf_width, view_range=cfg.wolf_view,
                        attack_range=cfg.wolf_attack, speed=cfg.wolf_speed)
        sheep = BodyType("sheep", view_range=cfg.sheep_view, speed=cfg.sheep_speed)
        interior = (cfg.map_size - 2) ** 2
        need = cfg.n_max * cfg.wolf_width**2 + n_sheep_max + cfg.walls * cfg.map_size**2
        if need > interior / 2:
            raise ValueError(
                f"map_size={cfg.map_size} too small: bodies and walls need {need:.0f} cells,"
                f" more than half of the {interior} interior cells"
            )
        self.cfg = cfg
        self.grid = Grid(cfg.map_size, cfg.map_size, (Group(wolf, 0, cfg.n_max), Group(sheep, cfg.n_max, n_sheep_max)),
                         can_attack=((False, True), (False, False)))
        self.obs_scale = 1 / 255
        self.max_steps = cfg.max_steps
        self.pos_extent = float(cfg.map_size - 1)
        self.n_walls = int(round(cfg.walls * cfg.map_size**2))
        channels = self.grid.channel_names()
        view = lambda b: (b.view_side, b.view_side, len(channels))
        teams = (Team("wolves", cfg.n_max, view(wolf), wolf.num_actions, wolf_range, channels),
                 Team("sheep", n_sheep_max, view(sheep), sheep.num_actions, sheep_range, channels))
        self._set_teams(teams, cfg.learner_team, cfg.opponent)

    # ----- episode ----------------------------------------------------------------
    def init_world(self, key: Array) -> PursuitState:
        k_nw, k_ns, k_walls, k_spawn = jax.random.split(key, 4)
        wolf_team, sheep_team = self.teams
        n_w = draw_count(k_nw, *wolf_team.agent_range)
        n_s = n_w if self.cfg.n_sheep is None else draw_count(k_ns, *sheep_team.agent_range)
        g = self.grid
        wolves, sheep = g.groups
        slots = jnp.arange(g.n)
        active = jnp.where(slots < wolves.stop, slots < n_w, slots - sheep.start < n_s)
        m = g.add_walls(jnp.asarray(g.base_map()), g.random_walls(k_walls, self.n_walls))
        m, pos, placed = g.place(k_spawn, m, active)  # a body that fits nowhere sits the episode out
        hp = jnp.ones(g.n, jnp.float32)
        return PursuitState(bodies=Bodies(map=m, pos=pos, hp=hp, alive=placed), n_wolves=n_w, n_sheep=n_s,
                            t=jnp.zeros((), jnp.int32))

    def transition_teams(self, key: Array, world: PursuitState, wolf_actions: Array,
                         sheep_actions: Array) -> tuple[PursuitState, TeamStep]:
        cfg, g = self.cfg, self.grid
        wolves = g.groups[0]
        acted = world.bodies.alive
        bodies, out = g.step(world.bodies, jnp.concatenate([wolf_actions, sheep_actions]))
        w, s = slice(0, wolves.stop), slice(wolves.stop, None)
        landed = out.target[w] >= 0
        reward = cfg.attack_penalty * out.attacked[w] + cfg.attack_reward * landed
        wolf_reward = jnp.where(acted[w], reward, 0.0).astype(jnp.float32)
        sheep_reward = jnp.where(acted[s], cfg.sheep_penalty * out.hits[s], 0.0).astype(jnp.float32)
        t = world.t + 1
        info = {
            "hits": landed.sum(),
            "misses": (out.attacked[w] & ~landed).sum(),
            "sheep_reward": (cfg.sheep_penalty * out.hits[s]).sum() / jnp.maximum(world.n_sheep, 1),
        }
        no_team_left = ~bodies.alive[w].any() | ~bodies.alive[s].any()
        step = TeamStep(rewards=(wolf_reward, sheep_reward), terminated=no_team_left,
                        truncated=(t >= cfg.max_steps) & ~no_team_left, info=info)
        return world.replace(bodies=bodies, t=t), step

    def info_spec(self) -> dict:
        return {"hits": jnp.zeros((), jnp.int32), "misses": jnp.zeros((), jnp.int32),
                "sheep_reward": jnp.zeros((), jnp.float32)}

    def observe_team(self, world: PursuitState, team: int, with_obs: bool = True) -> View:
        g = self.grid
        grp = g.groups[team]
        active = world.bodies.alive[grp.start: grp.stop]
        mask = jnp.zeros((grp.size, grp.body.num_actions), bool).at[:, grp.body.noop].set(True)
        mask = mask | active[:, None]
        obs = g.view(world.bodies, team) if with_obs else None
        return View(obs=obs, active=active, action_mask=mask, pos=g.positions(world.bodies, team))

    # ----- scripted sheep -----------------------------------------------------------
    def flee(self, key: Array, view: View, world: PursuitState) -> Array:
        """Move away from the centroid of the wolves in view (random when none is)."""
        sheep = self.grid.groups[1].body
        obs = view.obs  # [n, V, V, C], the sheep's views: the other team is the wolves
        side = obs.shape[1]
        c = (side - 1) / 2
        ys, xs = jnp.meshgrid(jnp.arange(side) - c, jnp.arange(side) - c, indexing="ij")
        wolf = obs[..., self.channel("other_presence")] > 0
        cnt = wolf.sum((1, 2))
        away = -jnp.stack([(wolf * xs).sum((1, 2)), (wolf * ys).sum((1, 2))], -1) / jnp.maximum(cnt, 1)[:, None]
        moves = jnp.asarray(sheep.moves, jnp.float32)
        score = moves @ away.T  # [M, n]
        noise = jax.random.uniform(key, score.shape) * 1e-3
        greedy = jnp.argmax(score.T + noise.T, axis=-1)
        rand = jax.random.randint(jax.random.fold_in(key, 1), greedy.shape, 0, len(moves))
        return jnp.where(cnt > 0, greedy, rand).astype(jnp.int32)
