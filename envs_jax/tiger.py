"""Cooperative Tiger (GCTDE-UDAN paper, Sec. V-A, Fig. 5(c); MAgent's ``tiger_deer``).

Tigers hunt deer on a walled 50 x 50 map with about 4% random obstacle cells. Rules per step
(the engine's order: attacks on pre-move positions, damage and deaths, recovery, moves):

* a tiger (1 x 1, view 4, attack range 1, speed 1, hp 8, damage 1) either moves to one of
  its 5 cells (including "stay") or attacks one of its 4 edge neighbours (9 actions);
* a deer (1 x 1, view 1, speed 1, hp 5, no attack) moves (5 actions); a live deer
  recovers ``deer_recover`` (0.2) hp per step, capped at its max hp, after the attacks;
* every tiger attack on a deer takes ``tiger_damage`` (1) hp from it, whether or not other
  tigers join in; a deer dies when its hp drops *below* 0 (MAgent's rule: a full deer
  survives five hits in one step and dies of a sixth) and leaves the map at once: it can
  no longer be hit and its slot is inactive (noop-only action mask) from then on;
* reward: a tiger whose attack hits a deer that at least one other tiger hits in the same
  step gets ``pair_reward`` (+1); a lone hit scores 0 (it still hurts the deer); a missed
  attack (empty cell, wall, another tiger) scores ``attack_penalty`` (0), which every
  attack pays;
* the episode terminates when no deer (or no tiger) is left on the map and is truncated
  after ``max_steps`` (200) steps.

Teams (:mod:`envs_jax.teams`): by default the tigers learn (``learner_team="tigers"``):
they are the agent axis (``n_max`` slots, 9 actions, ``9 x 9 x 5`` views) and the deer
follow ``opponent`` (``"random"``, the scripted ``"flee"`` or a
:class:`~envs_jax.teams.PolicyOpponent`). With ``learner_team="deer"`` the deer are the
agents (``n_max_deer`` slots, 5 moves, ``3 x 3 x 5`` views, a reward of ``deer_attacked``
(-0.1) per tiger attack they take plus ``deer_dead`` (-1) on the step they die) and the
tigers follow ``opponent`` (``"random"`` or a policy). Views have the engine's channels
(``obs_channels``: wall, own team's presence and hp, the other team's presence and hp);
positions are the eye cells over ``map_size - 1`` (``pos_extent``). The optimal return is
not known.

Global state (``View.state``, ``state_shape = (4 * (n_max + n_max_deer),)``, the same
whichever team learns): for every slot, tigers first, then deer, ``(alive, x, y, hp)``
with ``x, y`` over ``map_size - 1`` and ``hp`` over the body's max hp; zero for a slot
with no body on the map.

Metrics (``info``, per step): ``joint_hits`` (tiger attacks on a deer some other tiger
hit too), ``lone_hits``, ``misses``, ``deer_killed`` and ``tigers_died`` (only with
starvation, ``tiger_recover < 0``).

Choices where the paper is silent or differs from MAgent (all configurable):

* counts: the paper gives none ("agents need to cooperate in pairs"); as in pursuit,
  8-20 tigers per episode and as many deer (MAgent's bench setting at map 50 is 20 vs
  20; its ``tiger_deer_v4`` has 5 deer per tiger);
* tiger hp 8 and no recovery, as the paper's Table III (MAgent: hp 10, ``step_recover``
  -0.1, so tigers starve unless they eat; ``tiger_recover=-0.1, tiger_hp=10`` gives that,
  with ``kill_supply`` (8) hp to every tiger that takes part in a kill);
* three or more tigers on one deer: each still gets ``pair_reward`` (+1);
  ``per_partner=True`` gives ``pair_reward`` per other tiger (MAgent's ``tiger_deer_v4``:
  ``k - 1`` each for ``k`` tigers);
* the step that kills a deer still pays the joint hit (``reward_on_kill=True``); in MAgent
  the killer's op is KILL and its pair rule does not fire, which ``reward_on_kill=False``
  approximates (no pair reward for an attack on a deer that dies in that step);
* random walls as MAgent's ``tiger_deer`` (4%); observations are the view only (no
  MAgent feature vector). The engine's deviations from MAgent (simultaneous attacks and
  moves) are in :mod:`envs_jax.grid`.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from flax import struct

from envs_jax.core import Array, View
from envs_jax.grid import Bodies, BodyType, Outcome
from envs_jax.teams import GridTeamsEnv, Opponent


@dataclass(frozen=True)
class TigerConfig:
    """Parameters of Cooperative Tiger; the defaults are the paper's where it gives them."""

    map_size: int = 50
    n_tigers: int | tuple[int, int] = (8, 20)
    n_deer: int | tuple[int, int] | None = None  # None: as many as tigers
    n_max: int = 20  # tiger slots
    n_max_deer: int | None = None  # deer slots; None: n_max
    walls: float = 0.04  # fraction of the map made of random obstacle cells
    max_steps: int = 200
    tiger_view: float = 4.0
    tiger_attack: float = 1.0
    tiger_speed: float = 1.0
    tiger_hp: float = 8.0
    tiger_damage: float = 1.0
    tiger_recover: float = 0.0  # < 0: tigers starve (MAgent: -0.1)
    kill_supply: float = 8.0  # hp each tiger taking part in a kill gains (capped at tiger_hp)
    deer_view: float = 1.0
    deer_speed: float = 1.0
    deer_hp: float = 5.0
    deer_recover: float = 0.2
    pair_reward: float = 1.0  # to each tiger of a joint hit
    per_partner: bool = False  # True: pair_reward per other tiger on the same deer (MAgent v4)
    reward_on_kill: bool = True  # False: no pair reward for attacks on a deer that dies this step
    attack_penalty: float = 0.0  # paid by every tiger attack
    deer_attacked: float = -0.1  # a deer's reward per attack it takes
    deer_dead: float = -1.0  # a deer's reward on the step it dies
    opponent: str | Opponent = "random"  # drives the team that does not learn
    learner_team: str = "tigers"  # "tigers" | "deer": the team seen as the agents


@struct.dataclass
class TigerState:
    bodies: Bodies
    n_tigers: Array
    n_deer: Array
    t: Array


class Tiger(GridTeamsEnv):
    """Cooperative Tiger; the agents are the ``learner_team`` (tigers by default), the others follow ``opponent``."""

    name = "tiger"
    small = {"map_size": 14, "n_tigers": (2, 4), "n_max": 5}
    ends_early = True  # every deer killed
    scripted = {"flee": ("deer", "flee")}
    config = TigerConfig
    state_type = TigerState
    team_names = ("tigers", "deer")

    def __init__(self, **overrides):
        super().__init__(**overrides)
        self.state_shape = (4 * self.grid.n,)

    def check_config(self, cfg: TigerConfig) -> None:
        if cfg.tiger_attack <= 0 or cfg.tiger_damage <= 0:
            raise ValueError(f"tigers must be able to hurt deer: tiger_attack={cfg.tiger_attack},"
                             f" tiger_damage={cfg.tiger_damage} (both must be > 0)")
        if cfg.deer_recover < 0 or cfg.kill_supply < 0:
            raise ValueError(f"deer_recover and kill_supply must be >= 0, got {cfg.deer_recover}, {cfg.kill_supply}")

    def body_types(self, cfg: TigerConfig) -> tuple[BodyType, BodyType]:
        tiger = BodyType("tiger", hp=cfg.tiger_hp, view_range=cfg.tiger_view, attack_range=cfg.tiger_attack,
                         speed=cfg.tiger_speed, damage=cfg.tiger_damage, step_recover=cfg.tiger_recover)
        deer = BodyType("deer", hp=cfg.deer_hp, view_range=cfg.deer_view, speed=cfg.deer_speed,
                        step_recover=cfg.deer_recover, kill_supply=cfg.kill_supply)
        return tiger, deer

    # ----- rules ------------------------------------------------------------------
    def team_rewards(self, world: TigerState, bodies: Bodies, out: Outcome) -> tuple[Array, Array, dict]:
        cfg, (ti, de) = self.cfg, self.team_slots
        # the pair rule: a tiger's hit counts as joint when its deer took another tiger's attack too
        target = out.target[ti]
        landed = target >= 0
        victim = jnp.maximum(target, 0)
        partners = jnp.where(landed, out.hits[victim] - 1, 0)  # only tigers attack deer
        joint = partners > 0
        paid = joint if cfg.reward_on_kill else joint & ~out.killed[victim]
        score = jnp.where(paid, partners if cfg.per_partner else 1, 0)
        tiger_reward = cfg.pair_reward * score + cfg.attack_penalty * out.attacked[ti]
        deer_reward = cfg.deer_attacked * out.hits[de] + cfg.deer_dead * out.killed[de]
        info = {
            "joint_hits": joint.sum(),
            "lone_hits": (landed & ~joint).sum(),
            "misses": (out.attacked[ti] & ~landed).sum(),
            "deer_killed": out.killed[de].sum(),
            "tigers_died": out.killed[ti].sum(),
        }
        return tiger_reward, deer_reward, info

    def info_spec(self) -> dict:
        return {k: jnp.zeros((), jnp.int32) for k in ("joint_hits", "lone_hits", "misses", "deer_killed",
                                                       "tigers_died")}

    def observe_team(self, world: TigerState, team: int, with_obs: bool = True) -> View:
        g, b = self.grid, world.bodies
        scale = jnp.asarray([g.width - 1, g.height - 1], jnp.float32)
        hp = b.hp / jnp.asarray(g.tables["max_hp"])
        state = jnp.concatenate([jnp.ones((g.n, 1)), b.pos / scale, hp[:, None]], -1)
        state = jnp.where(b.alive[:, None], state, 0.0).astype(jnp.float32).reshape(-1)
        return self.team_view(b, team, with_obs, state)

