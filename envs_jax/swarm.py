"""Swarm: the 3 v 3 tank fight of the swarm-fighting paper (MA-POCA with behaviour cloning), in pure JAX.

The world of ``SPEC.md`` section 5 (``papers/swarm_fighting_poca_bc.txt``, section 2), rebuilt from the paper's
text; the Unity scene is not public, so every constant the paper does not give is chosen here and marked
"(chosen)". Units: metres, seconds, hp; x to the east, y to the north, headings anticlockwise from +x, in
``[0, 2 pi)``.

Arena and tanks: a walled ``width x height`` (200 m x 160 m) floor with no obstacles inside; ``n_tanks`` red
and as many green tanks (3, drawn per episode from the range when it is one; ``n_max`` 3 slots per team). A
tank is a vertical cylinder of radius ``tank_radius`` 2.5 m and height ``tank_height`` 2.5 m (chosen) with
``full_hp`` 100 hp (chosen). Red starts within ``spawn_depth`` 40 m of the west wall, green of the east wall
(chosen): slot ``k`` of a team at ``y = (k + 1) height / (n_max + 1)`` plus a uniform jitter of a quarter of
that spacing, at a uniform distance from its wall in ``[tank_radius, spawn_depth]``, heading at the enemy
side plus a uniform ``+-30`` degrees. Dead tanks are removed: they are not seen, hit, collided with or drawn.

Actions per tank, the mixed spec ``{"drive": Box((2,), -1, 1), "fire": Discrete(2)}``: ``drive`` is clipped to
``[-1, 1]``; ``drive[0]`` maps linearly to the forward speed ``v`` in ``speed_range`` ``[-10, 20]`` m/s (the
paper's; ``drive[0] = 0`` is 5 m/s, ``-1/3`` is standing still), ``drive[1]`` to the turn rate ``omega`` in
``[-max_turn_rate, max_turn_rate]`` (10 deg/s, the paper's). ``fire = 1`` fires (0 holds: the no-op, the only
choice of dead and inactive slots). Actions of dead and inactive slots are ignored.

One step is ``dt`` = 0.1 s (the paper's ``T_s`` is not given; its steps are Unity frames, chosen). Per step, in
this order:

1. move (the paper's eq. 1, first-order unicycle): ``x += v cos(phi) dt``, ``y += v sin(phi) dt``, ``phi +=
   omega dt`` (the position update uses the heading before the turn); positions are clipped to keep the disc
   inside the walls; every overlapping pair of live tanks is pushed apart along the line of their centres by
   half the overlap each (one simultaneous pass, so three tanks pressed together may keep a small overlap),
   then clipped to the walls again. A tank's velocity (observed, and given to its shells) is its actual
   displacement over ``dt``;
2. fire: a live tank with ``fire = 1`` whose reload is over and that has a free shell slot (``shell_slots`` 3
   shells in flight per tank, chosen) fires, and may fire again ``reload_steps`` 10 steps (1 s, chosen) later
   (the action mask allows ``fire`` only then). The shell starts ``muzzle_offset`` 3 m ahead of the tank's
   centre at ``barrel_height`` 2 m with the velocity ``muzzle_speed`` 30 m/s at ``elevation`` 10 degrees in the
   tank's frame plus the tank's own velocity (chosen: the paper says the launch is "relative to the agent's
   coordinate system" and has no muzzle-speed action, so a tank sets its range by driving). A stationary tank's
   shell lands ``shell_range`` (about 43 m) ahead of its centre on open ground. The paper's "fire and
   endurance limits" are not given: there is no ammunition or fuel limit;
3. shells fly (those fired this step too): ballistic, gravity ``gravity`` 9.81 m/s^2, no drag, integrated
   exactly. A shell explodes at the first moment within the step that it reaches the ground (``z = 0``), a
   wall (walls are infinitely high) or a live tank's cylinder, the shooter's own included, all computed in
   closed form (no tunnelling). A tank that fires facing a wall closer than its muzzle (``muzzle_offset`` is
   more than its radius) sets the shell off at the wall at once and hurts itself;
4. damage: every live tank within the blast radius ``eta`` (``blast_radius`` 8 m, chosen) of an explosion
   loses ``zeta (eta - D) / eta`` hp (the paper's eq. 2; ``zeta`` = ``max_damage`` 50 hp, chosen), ``D`` the
   horizontal distance from the explosion to the tank's centre; the shooter is not spared. A tank at 0 hp dies
   (leaves the agent mask: ``active`` False, stay-only action mask, zero observation, no reward after the
   step it dies on).

End of the fight (the paper's Algorithm 1, read from its prose): a team with live tanks whose enemies are all
dead wins (the episode terminates); both teams dead on the same step is a tie (terminates); at ``max_steps``
with both teams alive the fight is a tie and the episode is truncated. The paper's limit is 8000 Unity frames
(160 s at Unity's default 0.02 s); the default here is 1000 steps of 0.1 s (100 s, chosen for 2 CPU cores;
``max_steps=1600`` gives the paper's 160 s).

Rewards, the paper's Tables 3-4, for both teams alike; ``T`` is the step count after the step (the paper's
ResetTimer), ``M`` = ``max_steps`` (its MaxEnvironmentSteps), ``HP`` an agent's hp after the step, ``F`` =
``full_hp``, ``H_ij`` the damage agent ``i``'s shells did to tank ``j`` on the step (eq. 2's value, not capped
at the hp ``j`` had left). Agent terms, to agent
``i``:

* projectile hits opponent, per enemy ``j`` it damaged: ``0.1 H_ij / zeta + 0.15 HP / F``;
* opponent killed, per enemy ``j`` it damaged on the step ``j`` died (every shooter that damaged ``j`` on that
  step is credited; on top of the hit term): ``0.15 H_ij / zeta + 0.2 HP / F``;
* group wins: ``0.6 + 0.6 (HP / F) (1 - T / M)``;
* agent is killed: ``-0.2 + 0.1 T / M``;
* group failed: ``-0.1``;
* injures teammates, per teammate ``j`` (not itself, chosen): ``-0.2 H_ij / zeta``.

Group terms, to the team: opponent killed ``0.1`` per enemy that died on the step; group wins ``0.9 - 0.5 (T /
M + 0.2 HP_Sum)`` with ``HP_Sum`` the team's summed ``HP / F`` (as printed: more hp left makes this bonus
smaller); group ties ``-0.2 + 0.12 T / M``; group fails ``-0.8 + 0.5 T / M``. With ``group_in_reward`` (the
default) the team's group reward is added to the reward of every one of its agents that acted on the step;
either way the learning team's group reward is ``info["group_reward"]`` (for a learner with a group critic,
such as MA-POCA, that wants it apart; set ``group_in_reward=False`` then). An agent's reward is zero on
steps it did not act on (dead before the step or never in the fight), as everywhere in ``envs_jax``: ML-Agents
gives group rewards to dead members too, which a per-slot reward cannot.

Teams (:mod:`envs_jax.teams`): ``learner_team`` ("red" or "green", default "red") is the agent axis; the
other follows ``opponent``: ``"random"`` (drive uniform in its box, fire uniform among the legal choices),
``"charge"`` (scripted: turn toward the nearest enemy it sees, hold at ``shell_range``, fire when aimed
within 5 degrees and the range is within ``eta``; with no enemy in sight drive to the arena's centre at half
speed), ``"idle"`` (stand still, never fire) or any :class:`~envs_jax.teams.Opponent` returning the mixed
actions, such as a :class:`~envs_jax.teams.PolicyOpponent` (self-play: ``apply_fn(params, obs, action_mask,
key)`` returning ``{"drive", "fire"}``).

Observation per tank, flat ``float32`` (``obs_channels`` name every entry; zero for dead and inactive slots), in
its team's frame: red's positions, velocities and headings are the arena's, green's are turned half a circle
about the arena's centre (``x -> width - x``, ``y -> height - y``, velocities negated, headings plus ``pi``), so
each team sees itself start at the west wall and one policy can play either side (self-play):

* ``n_rays`` 14 rays of ``ray_length`` 35 m, evenly over 360 degrees from the heading (ray 0 straight ahead,
  anticlockwise), cast analytically against the 4 walls and the live tanks' discs: per ray the hit distance
  over ``ray_length`` (1 without a hit) and the one-hot tag ``none, wall, enemy, teammate``;
* itself: ``hp / F``, ``x / width``, ``y / height``, ``vx, vy`` over the top speed (20 m/s), ``cos, sin`` of
  the heading and the reload left (steps over ``reload_steps``);
* its ``n_max - 1`` teammates in slot order (the paper's Table 1, by communication): ``hp, x, y, vx, vy``
  scaled alike, zero for dead ones;
* the ``n_max`` enemies in slot order: ``seen, hp, x, y, vx, vy``, all zero unless seen. A live enemy is
  seen within ``view_range`` 100 m (chosen; the paper's range is not given) when it is in front (on the
  forward side of the line through the tank across its heading), and when behind only with
  ``behind_chance`` 20% per step (the paper's), drawn per observer and enemy from the step's key (at reset
  from the reset key) and kept in the state. Nothing occludes: the arena has no inner obstacles and tanks
  do not hide each other.

Global state (``View.state``): per tank, the observing team's slots first then the enemy's, ``alive, hp, x,
y, vx, vy, cos_h, sin_h, reload`` scaled as above in the team's frame (zero when dead), then ``T / M``: ``[18 n_max +
1]``. ``TimeStep.pos``: the team's ``(x, y) / 200`` in the arena's frame (``pos_extent`` 200 m, the longer side).

Metrics (``info``, per step, from the learning team's side): ``win``, ``loss``, ``tie`` (1 on the step the
fight ends that way), ``hits`` (enemy tanks its shells damaged, counted per shooter and enemy), ``kills``
(enemy tanks that died, whoever's shell), ``friendly_damage`` (hp its shells took from its own tanks, the
shooters' own included) and ``group_reward`` (its group terms above).

:meth:`Swarm.draw` gives a top view (north up, 3 px per metre): the floor, the walls, tanks as discs in their
team's colour with a dark heading mark, shells in flight as dark dots and the last step's explosions as
orange rings of the blast radius. The optimal return is not known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Array, Box, Discrete, View, agent_range, build_config, check_int, check_number, draw_count
from envs_jax.teams import Team, TeamStep, TwoTeamEnv

TEAMS = ("red", "green")
HOLD, FIRE = 0, 1
RAY_FEATURES = ("dist", "none", "wall", "enemy", "teammate")
SELF_FEATURES = ("hp", "x", "y", "vx", "vy", "cos_h", "sin_h", "reload")
MATE_FEATURES = ("hp", "x", "y", "vx", "vy")
ENEMY_FEATURES = ("seen", "hp", "x", "y", "vx", "vy")
STATE_FEATURES = ("alive", "hp", "x", "y", "vx", "vy", "cos_h", "sin_h", "reload")
AIM_TOLERANCE = math.radians(5.0)  # the charge opponent fires when aimed this close
TEAM_COLOURS = ((214, 48, 39), (46, 160, 67))
FLOOR, WALL, SHELL, BLAST = (226, 220, 200), (64, 64, 64), (30, 30, 30), (245, 150, 30)


@dataclass(frozen=True)
class SwarmConfig:
    """Parameters of the tank fight (module docstring): metres, seconds, degrees, hp."""

    n_tanks: int | tuple[int, int] = 3  # tanks per team at the start (both teams alike), or a (lo, hi) range
    n_max: int = 3  # tank slots per team
    max_steps: int = 1000  # steps before the fight ends in a tie (the paper: 8000 Unity frames)
    learner_team: str = "red"  # "red" or "green": the team that is the agent axis
    opponent: Any = "random"  # the other team: "random", "charge", "idle" or an Opponent
    width: float = 200.0  # arena extent along x (m)
    height: float = 160.0  # arena extent along y (m)
    dt: float = 0.1  # seconds per step (T_s of eq. 1)
    speed_range: tuple[float, float] = (-10.0, 20.0)  # forward speed at drive[0] = -1 and +1 (m/s)
    max_turn_rate: float = 10.0  # turn rate at drive[1] = +-1 (deg/s)
    tank_radius: float = 2.5  # m
    tank_height: float = 2.5  # m
    full_hp: float = 100.0  # FullHP
    n_rays: int = 14  # rays evenly over 360 degrees
    ray_length: float = 35.0  # m
    view_range: float = 100.0  # enemies farther than this are not seen (m)
    behind_chance: float = 0.2  # chance per step and enemy of seeing an enemy behind the tank
    muzzle_speed: float = 30.0  # shell speed relative to the tank (m/s)
    elevation: float = 10.0  # barrel elevation (deg)
    barrel_height: float = 2.0  # launch height (m)
    muzzle_offset: float = 3.0  # launch point ahead of the tank's centre (m)
    gravity: float = 9.81  # m/s^2
    blast_radius: float = 8.0  # eta (m)
    max_damage: float = 50.0  # zeta (hp)
    reload_steps: int = 10  # a tank fires at most once every this many steps
    shell_slots: int = 3  # shells in flight per tank, at most
    spawn_depth: float = 40.0  # tanks start within this distance of their team's wall (m)
    group_in_reward: bool = True  # add the group terms to every acting agent's reward (always in info)


@struct.dataclass
class SwarmWorld:
    """The fight; tank slots are red ``0..n_max-1`` then green ``n_max..2 n_max-1`` (``N = 2 n_max``)."""

    pos: Array  # [N, 2] float32 m
    heading: Array  # [N] float32 rad in [0, 2 pi)
    vel: Array  # [N, 2] float32 m/s, the last step's displacement over dt
    hp: Array  # [N] float32
    alive: Array  # [N] bool
    cooldown: Array  # [N] int32 steps before the tank may fire again
    shell_pos: Array  # [N, S, 3] float32 (x, y, z) of each shooter's shells in flight (zero when not)
    shell_vel: Array  # [N, S, 3] float32
    shell_live: Array  # [N, S] bool in flight
    blast: Array  # [N, S] bool exploded on the last step
    blast_pos: Array  # [N, S, 3] float32 where (zero when not)
    lucky: Array  # [N, n_max] bool this step's draw: tank i would see enemy e behind it
    n_tanks: Array  # [] int32 tanks per team this episode
    t: Array  # [] int32 steps taken


def _exit_time(x: Array, v: Array, size: float) -> Array:
    """Time until a point at ``x`` moving at ``v`` leaves ``[0, size]`` (0 if outside, inf if still)."""
    t_hi = (size - x) / jnp.where(v > 0, v, 1.0)
    t_lo = -x / jnp.where(v < 0, v, 1.0)
    t = jnp.where(v > 0, t_hi, jnp.where(v < 0, t_lo, jnp.inf))
    return jnp.where((x < 0) | (x > size), 0.0, jnp.maximum(t, 0.0))


class Swarm(TwoTeamEnv):
    """Three red against three green tanks in a walled arena: drive, turn, fire ballistic shells (module docstring)."""

    name = "swarm"
    scripted = {"charge": (None, "charge"), "idle": (None, "idle")}  # either team
    small = {"n_tanks": (1, 2), "n_max": 3}  # at most 2 of 3 slots: the third is always inactive
    obs_dtype = jnp.float32
    obs_scale = 1.0

    def __init__(self, **overrides: Any):
        cfg = build_config(SwarmConfig, overrides, "swarm")
        for f, lo in (("n_max", 1), ("max_steps", 1), ("n_rays", 1), ("reload_steps", 1), ("shell_slots", 1)):
            check_int(f, getattr(cfg, f), lo)
        tanks = agent_range("n_tanks", cfg.n_tanks, cfg.n_max)
        for f in ("width", "height", "dt", "max_turn_rate", "tank_radius", "tank_height", "full_hp", "ray_length",
                  "view_range", "muzzle_speed", "barrel_height", "muzzle_offset", "gravity", "blast_radius",
                  "max_damage", "spawn_depth"):
            check_number(f, getattr(cfg, f), positive=True)
        check_number("elevation", cfg.elevation, -90.0, 90.0)
        check_number("behind_chance", cfg.behind_chance, 0.0, 1.0)
        pair = isinstance(cfg.speed_range, tuple | list) and len(cfg.speed_range) == 2
        if not pair or (check_number("speed_range[0]", cfg.speed_range[0])
                        >= check_number("speed_range[1]", cfg.speed_range[1])):
            raise ValueError(f"speed_range must be a (low, high) pair with low < high, got {cfg.speed_range!r}")
        if not isinstance(cfg.group_in_reward, bool):
            raise ValueError(f"group_in_reward must be a bool, got {cfg.group_in_reward!r}")
        if cfg.muzzle_offset <= cfg.tank_radius:
            raise ValueError(f"muzzle_offset={cfg.muzzle_offset} must exceed tank_radius={cfg.tank_radius}")
        if cfg.spawn_depth <= cfg.tank_radius or 2 * cfg.spawn_depth > cfg.width or 4 * cfg.tank_radius > cfg.height:
            raise ValueError(f"the arena {cfg.width} x {cfg.height} m is too small for spawn_depth={cfg.spawn_depth}"
                             f" and tank_radius={cfg.tank_radius}")
        self.cfg = cfg
        self.max_steps = cfg.max_steps
        self.pos_extent = float(max(cfg.width, cfg.height))
        n = cfg.n_max
        self.state_shape = (2 * n * len(STATE_FEATURES) + 1,)
        self.ray_angles = np.arange(cfg.n_rays) * (2 * np.pi / cfg.n_rays)
        self.mates = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32).reshape(n, n - 1)
        self.top_speed = float(max(abs(cfg.speed_range[0]), abs(cfg.speed_range[1])))
        channels = self.channel_names(cfg)
        teams = tuple(Team(name, n, (len(channels),), 2, tanks, channels, self.action_spec) for name in TEAMS)
        self._set_teams(teams, cfg.learner_team, cfg.opponent)

    @staticmethod
    def channel_names(cfg: SwarmConfig) -> tuple[str, ...]:
        """Names of the observation's entries, in order (module docstring)."""
        names = [f"ray{k}_{f}" for k in range(cfg.n_rays) for f in RAY_FEATURES]
        names += list(SELF_FEATURES)
        names += [f"mate{m}_{f}" for m in range(cfg.n_max - 1) for f in MATE_FEATURES]
        names += [f"enemy{e}_{f}" for e in range(cfg.n_max) for f in ENEMY_FEATURES]
        return tuple(names)

    @property
    def action_spec(self) -> dict[str, Box | Discrete]:
        return {"drive": Box((2,), -1.0, 1.0), "fire": Discrete(2)}

    @property
    def shell_range(self) -> float:
        """Where a stationary tank's shell lands on open ground, metres ahead of the tank's centre."""
        cfg = self.cfg
        th = math.radians(cfg.elevation)
        vh, vz = cfg.muzzle_speed * math.cos(th), cfg.muzzle_speed * math.sin(th)
        flight = (vz + math.sqrt(vz * vz + 2 * cfg.gravity * cfg.barrel_height)) / cfg.gravity
        return cfg.muzzle_offset + vh * flight

    def _slots(self, team: int) -> slice:
        n = self.cfg.n_max
        return slice(team * n, (team + 1) * n)

    def _drive_value(self, v: float) -> float:
        """The ``drive[0]`` that gives the forward speed ``v``."""
        lo, hi = self.cfg.speed_range
        return 2 * (v - lo) / (hi - lo) - 1

    # ----- episode ----------------------------------------------------------------
    def init_world(self, key: Array) -> SwarmWorld:
        cfg, n = self.cfg, self.cfg.n_max
        k_n, k_x, k_y, k_h, k_luck = jax.random.split(key, 5)
        count = draw_count(k_n, *self.agent_range)
        slot = jnp.arange(2 * n) % n
        side = jnp.arange(2 * n) // n  # 0: red, at the west wall; 1: green, at the east wall
        alive = slot < count
        r = cfg.tank_radius
        depth = jax.random.uniform(k_x, (2 * n,), jnp.float32, r, cfg.spawn_depth)
        x = jnp.where(side == 0, depth, cfg.width - depth)
        spacing = cfg.height / (n + 1)
        y = spacing * (slot + 1) + jax.random.uniform(k_y, (2 * n,), jnp.float32, -0.25, 0.25) * spacing
        pos = jnp.stack([x, jnp.clip(y, r, cfg.height - r)], -1).astype(jnp.float32)
        heading = side * np.pi + jax.random.uniform(k_h, (2 * n,), jnp.float32, -np.pi / 6, np.pi / 6)
        heading = jnp.mod(heading, 2 * np.pi).astype(jnp.float32)
        s = cfg.shell_slots
        return SwarmWorld(
            pos=jnp.where(alive[:, None], pos, 0.0), heading=jnp.where(alive, heading, 0.0),
            vel=jnp.zeros((2 * n, 2), jnp.float32), hp=jnp.where(alive, cfg.full_hp, 0.0).astype(jnp.float32),
            alive=alive, cooldown=jnp.zeros(2 * n, jnp.int32),
            shell_pos=jnp.zeros((2 * n, s, 3), jnp.float32), shell_vel=jnp.zeros((2 * n, s, 3), jnp.float32),
            shell_live=jnp.zeros((2 * n, s), bool), blast=jnp.zeros((2 * n, s), bool),
            blast_pos=jnp.zeros((2 * n, s, 3), jnp.float32),
            lucky=jax.random.bernoulli(k_luck, cfg.behind_chance, (2 * n, n)), n_tanks=count,
            t=jnp.zeros((), jnp.int32))

    # ----- rules --------------------------------------------------------------------
    def move(self, world: SwarmWorld, drive: Array) -> tuple[Array, Array, Array]:
        """Eq. 1 for the live tanks, then the walls and the overlap push: new positions, headings, velocities."""
        cfg = self.cfg
        lo, hi = cfg.speed_range
        a = jnp.clip(drive.astype(jnp.float32), -1.0, 1.0)
        alive = world.alive
        v = jnp.where(alive, lo + (a[:, 0] + 1) * 0.5 * (hi - lo), 0.0)
        omega = jnp.where(alive, a[:, 1] * math.radians(cfg.max_turn_rate), 0.0)
        step = v[:, None] * jnp.stack([jnp.cos(world.heading), jnp.sin(world.heading)], -1) * cfg.dt
        pos = self.separate(self.clip_walls(world.pos + step), alive)
        pos = jnp.where(alive[:, None], pos, world.pos)
        heading = jnp.where(alive, jnp.mod(world.heading + omega * cfg.dt, 2 * np.pi), world.heading)
        vel = jnp.where(alive[:, None], (pos - world.pos) / cfg.dt, 0.0)
        return pos, heading.astype(jnp.float32), vel

    def clip_walls(self, pos: Array) -> Array:
        r = self.cfg.tank_radius
        return jnp.stack([jnp.clip(pos[:, 0], r, self.cfg.width - r), jnp.clip(pos[:, 1], r, self.cfg.height - r)], -1)

    def separate(self, pos: Array, alive: Array) -> Array:
        """Push every overlapping pair of live tanks apart by half the overlap each (one pass), then clip."""
        n2 = pos.shape[0]
        diff = pos[:, None, :] - pos[None, :, :]  # [N, N, 2]: i - j
        d = jnp.sqrt((diff**2).sum(-1))
        idx = jnp.arange(n2)
        pair = alive[:, None] & alive[None, :] & (idx[:, None] != idx[None, :])
        overlap = jnp.where(pair, jnp.maximum(2 * self.cfg.tank_radius - d, 0.0), 0.0)
        apart = jnp.stack([jnp.where(idx[:, None] < idx[None, :], -1.0, 1.0), jnp.zeros((n2, n2))], -1)
        unit = jnp.where((d > 1e-6)[..., None], diff / jnp.maximum(d, 1e-6)[..., None], apart)  # coincident: along x
        return self.clip_walls(pos + (0.5 * overlap[..., None] * unit).sum(1))

    def launch(self, world: SwarmWorld, pos: Array, heading: Array, vel: Array, fire: Array):
        """Shells of the tanks that fire (after the move): new shell slots, liveness, cooldowns."""
        cfg = self.cfg
        free = ~world.shell_live
        fired = world.alive & (fire == FIRE) & (world.cooldown == 0) & free.any(1)
        first = jnp.argmax(free, axis=1)
        new = (jnp.arange(cfg.shell_slots)[None, :] == first[:, None]) & fired[:, None]  # [N, S]
        ahead = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        th = math.radians(cfg.elevation)
        start = jnp.concatenate([pos + cfg.muzzle_offset * ahead, jnp.full((pos.shape[0], 1), cfg.barrel_height)], -1)
        v0 = jnp.concatenate([cfg.muzzle_speed * math.cos(th) * ahead + vel,
                              jnp.full((pos.shape[0], 1), cfg.muzzle_speed * math.sin(th))], -1)
        shell_pos = jnp.where(new[..., None], start[:, None, :], world.shell_pos).astype(jnp.float32)
        shell_vel = jnp.where(new[..., None], v0[:, None, :], world.shell_vel).astype(jnp.float32)
        cooldown = jnp.where(fired, cfg.reload_steps - 1, jnp.maximum(world.cooldown - 1, 0)).astype(jnp.int32)
        return shell_pos, shell_vel, world.shell_live | new, cooldown, fired

    def fly(self, shell_pos: Array, shell_vel: Array, live: Array, tank_pos: Array, tank_alive: Array):
        """One step of every shell in flight: where the others are after it, and which explode where."""
        cfg = self.cfg
        g, dt, r, ht = cfg.gravity, cfg.dt, cfg.tank_radius, cfg.tank_height
        x, y, z = shell_pos[..., 0], shell_pos[..., 1], shell_pos[..., 2]
        vz = shell_vel[..., 2]
        t_ground = (vz + jnp.sqrt(vz * vz + 2 * g * jnp.maximum(z, 0.0))) / g
        t_wall = jnp.minimum(_exit_time(x, shell_vel[..., 0], cfg.width), _exit_time(y, shell_vel[..., 1], cfg.height))
        # tanks: the shell is inside a cylinder while horizontally in its disc and below its top
        q = shell_pos[..., None, :2] - tank_pos[None, None, :, :]  # [N, S, M, 2]
        u = shell_vel[..., None, :2]
        a = (u * u).sum(-1)
        b = (q * u).sum(-1)
        c = (q * q).sum(-1) - r * r
        disc = b * b - a * c
        root = jnp.sqrt(jnp.maximum(disc, 0.0))
        a_safe = jnp.where(a > 0, a, 1.0)
        inside = c <= 0
        t_in = jnp.where(inside, 0.0, jnp.maximum((-b - root) / a_safe, 0.0))
        t_out = jnp.where(a > 0, (-b + root) / a_safe, jnp.inf)
        crosses = inside | ((a > 0) & (disc >= 0) & (b < 0))
        z3, vz3 = z[..., None], vz[..., None]

        def height(t):
            return z3 + vz3 * t - 0.5 * g * t * t

        t_end = jnp.minimum(t_out, dt)
        low_in = height(t_in) <= ht
        t_down = (vz3 + jnp.sqrt(jnp.maximum(vz3 * vz3 + 2 * g * (z3 - ht), 0.0))) / g  # falls through the top
        hits = crosses & tank_alive[None, None, :] & (t_in <= dt) & (low_in | (height(t_end) <= ht))
        t_tank = jnp.where(hits, jnp.where(low_in, t_in, t_down), jnp.inf).min(-1)
        tau = jnp.minimum(jnp.minimum(t_ground, t_wall), t_tank)
        boom = live & (tau <= dt)
        tc = jnp.clip(tau, 0.0, dt)[..., None]
        drop = jnp.asarray([0.0, 0.0, -0.5 * g], jnp.float32)
        at = shell_pos + shell_vel * tc + drop * tc * tc
        at = jnp.stack([jnp.clip(at[..., 0], 0.0, cfg.width), jnp.clip(at[..., 1], 0.0, cfg.height),
                        jnp.maximum(at[..., 2], 0.0)], -1)
        flying = live & ~boom
        moved = shell_pos + shell_vel * dt + drop * (dt * dt)
        vel = shell_vel + jnp.asarray([0.0, 0.0, -g * dt], jnp.float32)
        return (jnp.where(flying[..., None], moved, 0.0).astype(jnp.float32),
                jnp.where(flying[..., None], vel, 0.0).astype(jnp.float32), flying, boom,
                jnp.where(boom[..., None], at, 0.0).astype(jnp.float32))

    def damage(self, blast: Array, blast_pos: Array, tank_pos: Array, tank_alive: Array) -> Array:
        """``H [shooter, tank]``: hp each shooter's explosions take from each live tank (eq. 2)."""
        cfg = self.cfg
        d = jnp.sqrt(((blast_pos[..., None, :2] - tank_pos[None, None, :, :]) ** 2).sum(-1))  # [N, S, M]
        h = cfg.max_damage * jnp.maximum(cfg.blast_radius - d, 0.0) / cfg.blast_radius
        return jnp.where(blast[..., None] & tank_alive[None, None, :], h, 0.0).sum(1)

    def transition_teams(self, key: Array, world: SwarmWorld, actions_0: Any, actions_1: Any) -> tuple[Any, TeamStep]:
        cfg, n = self.cfg, self.cfg.n_max
        drive = jnp.concatenate([actions_0["drive"], actions_1["drive"]]).astype(jnp.float32)
        fire = jnp.concatenate([actions_0["fire"], actions_1["fire"]])
        acted = world.alive
        pos, heading, vel = self.move(world, drive)
        shell_pos, shell_vel, live, cooldown, _ = self.launch(world, pos, heading, vel, fire)
        shell_pos, shell_vel, live, blast, blast_pos = self.fly(shell_pos, shell_vel, live, pos, acted)
        hurt = self.damage(blast, blast_pos, pos, acted)  # [N, N]
        hp = jnp.where(acted, jnp.maximum(world.hp - hurt.sum(0), 0.0), world.hp)
        died = acted & (hp <= 0)
        alive = acted & ~died
        t = world.t + 1
        rewards, group, outcome = self.rewards(hurt, hp, died, alive, acted, t)
        left = jnp.stack([alive[:n].any(), alive[n:].any()])
        timeout = (t >= cfg.max_steps) & left.all()
        me, other = self._slots(self.learner_index), self._slots(self.opponent_index)
        enemy_of_me = np.arange(2 * n) // n != self.learner_index
        info = {
            "win": outcome["win"][self.learner_index], "loss": outcome["loss"][self.learner_index],
            "tie": outcome["tie"],
            "hits": ((hurt[me] > 0) & enemy_of_me[None, :]).sum().astype(jnp.int32),
            "kills": died[other].sum().astype(jnp.int32),
            "friendly_damage": jnp.where(enemy_of_me[None, :], 0.0, hurt[me]).sum().astype(jnp.float32),
            "group_reward": group[self.learner_index],
        }
        new = world.replace(pos=pos, heading=heading, vel=vel, hp=hp.astype(jnp.float32), alive=alive,
                            cooldown=cooldown, shell_pos=shell_pos, shell_vel=shell_vel, shell_live=live,
                            blast=blast, blast_pos=blast_pos,
                            lucky=jax.random.bernoulli(key, cfg.behind_chance, (2 * n, n)), t=t)
        step = TeamStep(rewards=(rewards[:n], rewards[n:]), terminated=~left.all(), truncated=timeout, info=info)
        return new, step

    def rewards(self, hurt: Array, hp: Array, died: Array, alive: Array, acted: Array, t: Array):
        """Tables 3-4: per-slot rewards ``[N]``, each team's group reward ``[2]`` and the outcome (module docstring)."""
        cfg, n = self.cfg, self.cfg.n_max
        side = np.arange(2 * n) // n
        enemy = side[:, None] != side[None, :]
        mate = ~enemy & ~np.eye(2 * n, dtype=bool)
        frac = t.astype(jnp.float32) / cfg.max_steps
        hpf = hp / cfg.full_hp
        share = hurt / cfg.max_damage
        hit = enemy & (hurt > 0)
        kill = hit & died[None, :]
        agent = (jnp.where(hit, 0.1 * share + 0.15 * hpf[:, None], 0.0).sum(1)
                 + jnp.where(kill, 0.15 * share + 0.2 * hpf[:, None], 0.0).sum(1)
                 - 0.2 * jnp.where(mate, share, 0.0).sum(1))
        left = jnp.stack([alive[:n].any(), alive[n:].any()])
        win = left & ~left[::-1]
        loss = ~left & left[::-1]
        tie = ~left.any() | ((t >= cfg.max_steps) & left.all())
        agent = (agent + jnp.where(win[side], 0.6 + 0.6 * hpf * (1 - frac), 0.0)
                 + jnp.where(died, -0.2 + 0.1 * frac, 0.0) + jnp.where(loss[side], -0.1, 0.0))
        kills = jnp.stack([died[n:].sum(), died[:n].sum()]).astype(jnp.float32)
        hp_sum = jnp.stack([hpf[:n].sum(), hpf[n:].sum()])
        group = (0.1 * kills + jnp.where(win, 0.9 - 0.5 * (frac + 0.2 * hp_sum), 0.0)
                 + jnp.where(tie, -0.2 + 0.12 * frac, 0.0) + jnp.where(loss, -0.8 + 0.5 * frac, 0.0))
        total = agent + group[side] if cfg.group_in_reward else agent
        outcome = {"win": win.astype(jnp.float32), "loss": loss.astype(jnp.float32), "tie": tie.astype(jnp.float32)}
        return jnp.where(acted, total, 0.0).astype(jnp.float32), group.astype(jnp.float32), outcome

    def info_spec(self) -> dict:
        f, i = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        return {"win": f, "loss": f, "tie": f, "hits": i, "kills": i, "friendly_damage": f, "group_reward": f}

    # ----- what the tanks see -------------------------------------------------------
    def rays(self, world: SwarmWorld, team: int) -> tuple[Array, Array]:
        """Team ``team``'s rays: hit distance over ``ray_length`` ``[n, R]`` (1: no hit) and tags ``[n, R, 4]``."""
        cfg, n = self.cfg, self.cfg.n_max
        sl = self._slots(team)
        origin = world.pos[sl]
        ang = world.heading[sl][:, None] + jnp.asarray(self.ray_angles, jnp.float32)[None, :]  # [n, R]
        dx, dy = jnp.cos(ang), jnp.sin(ang)
        t_wall = jnp.minimum(_exit_time(origin[:, :1], dx, cfg.width), _exit_time(origin[:, 1:], dy, cfg.height))
        q = world.pos[None, :, :] - origin[:, None, :]  # [n, N, 2]: centres from the observer
        b = q[:, None, :, 0] * dx[:, :, None] + q[:, None, :, 1] * dy[:, :, None]  # [n, R, N]
        c = (q * q).sum(-1)[:, None, :] - cfg.tank_radius**2
        disc = b * b - c
        t = b - jnp.sqrt(jnp.maximum(disc, 0.0))
        others = world.alive[None, :] & (np.arange(2 * n)[None, :] != (team * n + np.arange(n))[:, None])  # [n, N]
        t = jnp.where((disc >= 0) & (t >= 0) & others[:, None, :], t, jnp.inf)
        enemy = np.arange(2 * n) // n != team
        t_enemy = jnp.where(enemy, t, jnp.inf).min(-1)
        t_mate = jnp.where(enemy, jnp.inf, t).min(-1)
        t_tank = jnp.minimum(t_enemy, t_mate)
        near = jnp.minimum(t_wall, t_tank)
        hit = near <= cfg.ray_length
        wall = hit & (t_wall <= t_tank)
        foe = hit & ~wall & (t_enemy <= t_mate)
        tags = jnp.stack([~hit, wall, foe, hit & ~wall & ~foe], -1)
        return jnp.where(hit, near / cfg.ray_length, 1.0), tags

    def seen(self, world: SwarmWorld, team: int) -> Array:
        """``[n, n]``: which enemies each of team ``team``'s tanks sees (in range; in front, or by this step's luck)."""
        cfg = self.cfg
        sl, en = self._slots(team), self._slots(1 - team)
        rel = world.pos[en][None, :, :] - world.pos[sl][:, None, :]  # [n, n, 2]
        h = world.heading[sl]
        ahead = rel[..., 0] * jnp.cos(h)[:, None] + rel[..., 1] * jnp.sin(h)[:, None] >= 0
        near = (rel * rel).sum(-1) <= cfg.view_range**2
        return world.alive[sl][:, None] & world.alive[en][None, :] & near & (ahead | world.lucky[sl])

    def team_frame(self, world: SwarmWorld, team: int) -> tuple[Array, Array, Array]:
        """Every tank's ``(pos, vel, heading)`` in ``team``'s frame: the arena's own for red, turned half a circle
        about the arena's centre for green, so that each team sees itself start at the west wall."""
        if team == 0:
            return world.pos, world.vel, world.heading
        size = jnp.asarray([self.cfg.width, self.cfg.height], jnp.float32)
        return size - world.pos, -world.vel, jnp.mod(world.heading + np.pi, 2 * np.pi)

    def features(self, world: SwarmWorld, team: int) -> Array:
        """Per tank ``[N, 5]``: ``hp, x, y, vx, vy`` scaled as observed, in ``team``'s frame."""
        cfg = self.cfg
        pos, vel, _ = self.team_frame(world, team)
        scale = jnp.asarray([cfg.width, cfg.height], jnp.float32)
        return jnp.concatenate([(world.hp / cfg.full_hp)[:, None], pos / scale, vel / self.top_speed], -1)

    def team_obs(self, world: SwarmWorld, team: int) -> Array:
        cfg, n = self.cfg, self.cfg.n_max
        sl, en = self._slots(team), self._slots(1 - team)
        dist, tags = self.rays(world, team)
        ray = jnp.concatenate([dist[..., None], tags.astype(jnp.float32)], -1).reshape(n, -1)
        feat = self.features(world, team)
        h = self.team_frame(world, team)[2][sl]
        own = jnp.concatenate([feat[sl], jnp.cos(h)[:, None], jnp.sin(h)[:, None],
                               (world.cooldown[sl] / cfg.reload_steps)[:, None]], -1)
        mates = team * n + self.mates
        mate = jnp.where(world.alive[mates][..., None], feat[mates], 0.0).reshape(n, (n - 1) * len(MATE_FEATURES))
        foes = jnp.concatenate([jnp.ones((n, 1), jnp.float32), feat[en]], -1)
        foe = jnp.where(self.seen(world, team)[..., None], foes[None, :, :], 0.0).reshape(n, n * len(ENEMY_FEATURES))
        obs = jnp.concatenate([ray, own, mate, foe], -1)
        return jnp.where(world.alive[sl][:, None], obs, 0.0).astype(jnp.float32)

    def global_state(self, world: SwarmWorld, team: int) -> Array:
        cfg, n = self.cfg, self.cfg.n_max
        order = np.concatenate([np.arange(n) + team * n, np.arange(n) + (1 - team) * n])
        heading = self.team_frame(world, team)[2]
        per = jnp.concatenate([world.alive[:, None].astype(jnp.float32), self.features(world, team),
                               jnp.cos(heading)[:, None], jnp.sin(heading)[:, None],
                               (world.cooldown / cfg.reload_steps)[:, None]], -1)
        per = jnp.where(world.alive[:, None], per, 0.0)[order]
        return jnp.concatenate([per.reshape(-1), (world.t / cfg.max_steps)[None]]).astype(jnp.float32)

    def observe_team(self, world: SwarmWorld, team: int, with_obs: bool = True) -> View:
        sl = self._slots(team)
        alive = world.alive[sl]
        can_fire = alive & (world.cooldown[sl] == 0) & (~world.shell_live[sl]).any(1)
        mask = jnp.stack([jnp.ones_like(alive), can_fire], -1)
        pos = jnp.where(alive[:, None], world.pos[sl] / self.pos_extent, 0.0).astype(jnp.float32)
        obs = self.team_obs(world, team) if with_obs else None
        return View(obs=obs, active=alive, action_mask=mask, state=self.global_state(world, team), pos=pos)

    # ----- scripted opponents -------------------------------------------------------
    def charge(self, key: Array, view: View, world: SwarmWorld, team: int | None = None) -> dict[str, Array]:
        """Turn toward the nearest enemy in sight, hold at ``shell_range``, fire when aimed; none in sight: drive
        to the centre at half speed. Drives the opponent team, or ``team`` (0 red, 1 green) when given."""
        cfg = self.cfg
        team = self.opponent_index if team is None else team
        sl, en = self._slots(team), self._slots(1 - team)
        seen = self.seen(world, team)
        rel = world.pos[en][None, :, :] - world.pos[sl][:, None, :]
        d = jnp.sqrt((rel * rel).sum(-1))
        nearest = jnp.argmin(jnp.where(seen, d, jnp.inf), axis=1)
        pick = jnp.arange(rel.shape[1])[None, :] == nearest[:, None]  # [n, n] one-hot of the nearest seen
        target = jnp.where(pick[..., None], rel, 0.0).sum(1)
        sight = seen.any(1)
        centre = jnp.asarray([cfg.width / 2, cfg.height / 2], jnp.float32) - world.pos[sl]
        aim = jnp.where(sight[:, None], target, centre)
        dist = jnp.sqrt((aim * aim).sum(-1))
        err = jnp.mod(jnp.arctan2(aim[:, 1], aim[:, 0]) - world.heading[sl] + np.pi, 2 * np.pi) - np.pi
        turn = jnp.clip(err / (math.radians(cfg.max_turn_rate) * cfg.dt), -1.0, 1.0)
        rng = self.shell_range
        hold = jnp.where(dist > rng + 5, 1.0, jnp.where(dist < rng - 5, -1.0, self._drive_value(0.0)))
        forward = jnp.where(sight, hold, self._drive_value(0.5 * cfg.speed_range[1]))
        fire = sight & (jnp.abs(err) < AIM_TOLERANCE) & (jnp.abs(dist - rng) < cfg.blast_radius)
        fire = fire & view.action_mask[:, FIRE]  # only when it may (else the world holds anyway): legal actions
        return {"drive": jnp.stack([forward, turn], -1).astype(jnp.float32), "fire": fire.astype(jnp.int32)}

    def idle(self, key: Array, view: View, world: SwarmWorld, team: int | None = None) -> dict[str, Array]:
        """Stand still and never fire."""
        n = self.cfg.n_max
        drive = jnp.zeros((n, 2), jnp.float32).at[:, 0].set(self._drive_value(0.0))
        return {"drive": drive, "fire": jnp.full(n, HOLD, jnp.int32)}

    # ----- pictures -----------------------------------------------------------------
    def draw(self, state: Any, scale: float = 3.0) -> np.ndarray:
        """RGB ``uint8 [H, W, 3]`` top view of ``state`` (a world or a ``Match``), north up, ``scale`` px per metre."""
        cfg = self.cfg
        st = jax.tree.map(np.asarray, getattr(state, "world", state))
        if st.pos.shape != (2 * cfg.n_max, 2):
            raise ValueError(f"pos of shape {st.pos.shape} does not match {(2 * cfg.n_max, 2)} (batched state?)")
        w, h = int(round(cfg.width * scale)), int(round(cfg.height * scale))
        img = np.empty((h, w, 3), np.uint8)
        img[...] = FLOOR
        edge = max(2, int(round(scale)))
        img[:edge], img[-edge:], img[:, :edge], img[:, -edge:] = WALL, WALL, WALL, WALL
        px = (np.arange(w) + 0.5) / scale
        py = cfg.height - (np.arange(h) + 0.5) / scale

        def disc(cx, cy, radius, colour, ring=None):
            cols = np.flatnonzero(np.abs(px - cx) <= radius)
            rows = np.flatnonzero(np.abs(py - cy) <= radius)
            if not len(cols) or not len(rows):
                return
            xx, yy = np.meshgrid(px[cols], py[rows])
            d2 = (xx - cx) ** 2 + (yy - cy) ** 2
            inside = d2 <= radius**2 if ring is None else (d2 <= radius**2) & (d2 >= (radius - ring) ** 2)
            img[rows[0]: rows[-1] + 1, cols[0]: cols[-1] + 1][inside] = colour

        r = cfg.tank_radius
        for i in np.flatnonzero(st.alive):
            colour = np.asarray(TEAM_COLOURS[i // cfg.n_max], np.uint8)
            disc(*st.pos[i], r, (colour * 0.55).astype(np.uint8))
            disc(*st.pos[i], r - 1.5 / scale, colour)
            ahead = np.array([np.cos(st.heading[i]), np.sin(st.heading[i])])
            for k in np.linspace(0.0, r + 1.5, 8):
                disc(*(st.pos[i] + k * ahead), 0.6, WALL)
        for i, s in zip(*np.nonzero(st.shell_live), strict=True):
            disc(*st.shell_pos[i, s, :2], 0.8 + 0.1 * st.shell_pos[i, s, 2], SHELL)
        for i, s in zip(*np.nonzero(st.blast), strict=True):
            disc(*st.blast_pos[i, s, :2], cfg.blast_radius, BLAST, ring=1.5 / scale)
        return img
