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
learner adds agent ids or last actions if it wants them). The engine's deviations from
MAgent (simultaneous moves and attacks) are in :mod:`envs_jax.grid`.

Global state (``View.state``, the same whichever team learns; MAgent's minimap idea):
with ``minimap = side`` (an int from 0 to ``map_size``, default 10; 0: no global state,
``state_shape`` None), ``state_shape = (3 * side * side + 2,)``, flat ``float32``: the
whole map (border included) pooled to ``side x side`` blocks (the engine's
``Grid.minimap``: row ``y`` goes to block row ``y * side // map_size``, columns alike, so
blocks differ by at most one row or column when ``side`` does not divide ``map_size``),
row-major ``[side, side, 3]`` with per block the fraction of its cells that are wall,
covered by wolves and covered by sheep; then the live wolf count over ``n_max`` and the
live sheep count over the sheep slots (``n_max_sheep``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, View
from envs_jax.grid import Bodies, BodyType, Outcome
from envs_jax.teams import GridTeamsEnv, Opponent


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
    minimap: int = 10  # side of the global state's coarse map; 0: no global state


@struct.dataclass
class PursuitState:
    bodies: Bodies
    n_wolves: Array
    n_sheep: Array
    t: Array


class Pursuit(GridTeamsEnv):
    """Cooperative Pursuit; the agents are the ``learner_team`` (wolves by default), the others follow ``opponent``."""

    name = "pursuit"
    small = {"map_size": 20, "n_wolves": (2, 5), "n_max": 8}
    ends_early = False  # a team with no body left never happens: sheep do not die
    scripted = {"flee": ("sheep", "flee")}
    config = PursuitConfig
    state_type = PursuitState
    team_names = ("wolves", "sheep")
    int_options = (*GridTeamsEnv.int_options, ("wolf_width", 1), ("minimap", 0))

    def __init__(self, **overrides: Any):
        super().__init__(**overrides)
        side = self.cfg.minimap
        self.state_shape = (side * side * (1 + len(self.grid.groups)) + 2,) if side else None

    def check_config(self, cfg: PursuitConfig) -> None:
        if cfg.minimap > cfg.map_size:
            raise ValueError(f"minimap must be at most map_size={cfg.map_size}, got {cfg.minimap}")

    def body_types(self, cfg: PursuitConfig) -> tuple[BodyType, BodyType]:
        wolf = BodyType("wolf", width=cfg.wolf_width, view_range=cfg.wolf_view,
                        attack_range=cfg.wolf_attack, speed=cfg.wolf_speed)
        return wolf, BodyType("sheep", view_range=cfg.sheep_view, speed=cfg.sheep_speed)

    # ----- rules ------------------------------------------------------------------
    def team_rewards(self, world: PursuitState, bodies: Bodies, out: Outcome) -> tuple[Array, Array, dict]:
        cfg, (w, s) = self.cfg, self.team_slots
        landed = out.target[w] >= 0
        wolf_reward = cfg.attack_penalty * out.attacked[w] + cfg.attack_reward * landed
        sheep_reward = cfg.sheep_penalty * out.hits[s]
        info = {
            "hits": landed.sum(),
            "misses": (out.attacked[w] & ~landed).sum(),
            "sheep_reward": sheep_reward.sum() / jnp.maximum(world.n_sheep, 1),
        }
        return wolf_reward, sheep_reward, info

    def info_spec(self) -> dict:
        return {"hits": jnp.zeros((), jnp.int32), "misses": jnp.zeros((), jnp.int32),
                "sheep_reward": jnp.zeros((), jnp.float32)}

    def observe_team(self, world: PursuitState, team: int, with_obs: bool = True) -> View:
        return self.team_view(world.bodies, team, with_obs, self.global_state(world.bodies))

    def global_state(self, bodies: Bodies) -> Array | None:
        """The minimap flattened, then the live wolves over ``n_max`` and the live sheep over their slots
        (module docstring); None with ``minimap=0``."""
        if not self.cfg.minimap:
            return None
        live = jnp.stack([bodies.alive[s].sum() for s in self.team_slots]).astype(jnp.float32)
        slots = jnp.asarray([g.size for g in self.grid.groups], jnp.float32)
        return jnp.concatenate([self.grid.minimap(bodies, self.cfg.minimap).reshape(-1), live / slots])

    # ----- scripted sheep -----------------------------------------------------------
    def flee(self, key: Array, view: View, world: PursuitState) -> Array:
        """Move away from the centroid of the wolves in view (random when none is)."""
        sheep = self.grid.groups[1].body
        away, cnt = self.away_from_others(view.obs)  # the sheep's views: the other team is the wolves
        moves = jnp.asarray(sheep.moves, jnp.float32)
        score = moves @ away.T  # [M, n]
        noise = jax.random.uniform(key, score.shape) * 1e-3
        greedy = jnp.argmax(score.T + noise.T, axis=-1)
        rand = jax.random.randint(jax.random.fold_in(key, 1), greedy.shape, 0, len(moves))
        return jnp.where(cnt > 0, greedy, rand).astype(jnp.int32)
