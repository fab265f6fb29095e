"""The swarm tank fight (``envs_jax.swarm``): kinematics, rays, sight, shells, blasts, death, rewards, episode end.

Every test sets a fight up by hand (``fight``) and steps it with jitted steps; the contract test covers the
protocol (``tests/test_contract.py -k swarm``)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.render import frame, save_gif
from envs_jax.swarm import Swarm
from envs_jax.teams import Match

ENV = Swarm(opponent="idle")
CFG = ENV.cfg
N = CFG.n_max
STEP = jax.jit(ENV.transition_teams)  # both teams' actions
ENV_STEP = jax.jit(ENV.step)  # red learns, green idles
OBSERVE = jax.jit(ENV.observe_team, static_argnums=1)
KEY = jax.random.PRNGKey(0)
STILL = ENV._drive_value(0.0)


def fight(pos, heading=None, hp=None, env=ENV):
    """A hand-set world: ``pos {slot: (x, y)}`` (red slots first, then green; unlisted slots are not in the fight),
    headings (default 0) and hp (default full)."""
    n2 = 2 * env.cfg.n_max
    w = env.init_world(KEY)
    p, h, alive = np.zeros((n2, 2), np.float32), np.zeros(n2, np.float32), np.zeros(n2, bool)
    for s, xy in pos.items():
        p[s], alive[s] = xy, True
    for s, v in (heading or {}).items():
        h[s] = v
    life = np.where(alive, env.cfg.full_hp, 0.0).astype(np.float32)
    for s, v in (hp or {}).items():
        life[s] = v
    return w.replace(pos=jnp.asarray(p), heading=jnp.asarray(h), hp=jnp.asarray(life), alive=jnp.asarray(alive),
                     vel=jnp.zeros_like(w.vel), lucky=jnp.zeros_like(w.lucky))


def orders(drive=None, fire=(), env=ENV):
    """Both teams' actions: ``drive {slot: (a0, a1)}`` and the slots that fire; the others stand still and hold."""
    n = env.cfg.n_max
    d = np.tile(np.float32([STILL, 0.0]), (2 * n, 1))
    for s, v in (drive or {}).items():
        d[s] = v
    f = np.zeros(2 * n, np.int32)
    f[list(fire)] = 1
    return ({"drive": jnp.asarray(d[:n]), "fire": jnp.asarray(f[:n])},
            {"drive": jnp.asarray(d[n:]), "fire": jnp.asarray(f[n:])})


def at(obs, name):
    return np.asarray(obs)[..., ENV.channel(name)]


# ----------------------------------------------------------------------------- motion
def test_kinematics_straight_lines_walls_and_overlap():
    w = fight({0: (50.0, 80.0), 1: (190.0, 20.0), 3: (150.0, 140.0)})
    a = orders({0: (1.0, 0.0), 1: (1.0, 0.0), 3: (-1.0, 0.0)})  # 20 m/s east; into the east wall; 10 m/s backwards
    for _ in range(10):
        w, _ = STEP(KEY, w, *a)
    np.testing.assert_allclose(w.pos[0], [70.0, 80.0], atol=1e-3)
    np.testing.assert_allclose(w.pos[1], [CFG.width - CFG.tank_radius, 20.0], atol=1e-3)  # stopped by the wall
    np.testing.assert_allclose(w.pos[3], [140.0, 140.0], atol=1e-3)
    np.testing.assert_allclose(w.vel[0], [20.0, 0.0], atol=1e-2)
    np.testing.assert_allclose(w.vel[1], [0.0, 0.0], atol=1e-2)  # the actual displacement
    np.testing.assert_allclose(w.vel[3], [-10.0, 0.0], atol=1e-2)
    # overlapping tanks are pushed apart by half the overlap each
    w, _ = STEP(KEY, fight({0: (100.0, 80.0), 3: (103.0, 80.0)}), *orders())
    np.testing.assert_allclose(np.asarray(w.pos)[[0, 3]], [[99.0, 80.0], [104.0, 80.0]], atol=1e-3)


def test_kinematics_turn_at_constant_rate():
    x, y, phi = 50.0, 80.0, 0.3
    w = fight({0: (x, y), 3: (150.0, 140.0)}, heading={0: phi})
    a = orders({0: (0.0, 1.0)})  # drive[0] = 0: 5 m/s; drive[1] = 1: +10 deg/s
    v, omega, dt = 5.0, math.radians(CFG.max_turn_rate), CFG.dt
    for _ in range(40):
        w, _ = STEP(KEY, w, *a)
        x, y, phi = x + v * math.cos(phi) * dt, y + v * math.sin(phi) * dt, phi + omega * dt  # eq. 1
        np.testing.assert_allclose(w.pos[0], [x, y], atol=1e-3)
        assert float(w.heading[0]) == pytest.approx(phi, abs=1e-5)
    obs = OBSERVE(w, 0).obs[0]
    assert at(obs, "cos_h") == pytest.approx(math.cos(phi), abs=1e-5)
    assert at(obs, "x") == pytest.approx(x / CFG.width, abs=1e-5)


# ----------------------------------------------------------------------------- perception
def test_rays_against_walls_and_tanks():
    step = 2 * math.pi / CFG.n_rays
    mate = (100.0 + 15.0 * math.cos(2 * step), 20.0 + 15.0 * math.sin(2 * step))  # on ray 2, 15 m away
    w = fight({0: (100.0, 20.0), 1: mate, 3: (120.0, 20.0)})  # green 3 on ray 0, 20 m away
    obs = OBSERVE(w, 0).obs[0]
    expect = {0: ("enemy", 17.5), 2: ("teammate", 12.5)}
    for k in range(CFG.n_rays):  # south wall (y = 0) 20 m below: rays pointing down hit it within 35 m
        s = math.sin(k * step)
        if s < 0 and 20.0 / -s <= CFG.ray_length:
            expect[k] = ("wall", 20.0 / -s)
    assert sorted(k for k, (tag, _) in expect.items() if tag == "wall") == [9, 10, 11, 12]
    for k in range(CFG.n_rays):
        tag, d = expect.get(k, ("none", CFG.ray_length))
        assert at(obs, f"ray{k}_dist") == pytest.approx(d / CFG.ray_length, abs=1e-5), k
        tags = [at(obs, f"ray{k}_{t}") for t in ("none", "wall", "enemy", "teammate")]
        assert tags == [float(t == tag) for t in ("none", "wall", "enemy", "teammate")], k
    # a dead tank is not there any more
    obs = OBSERVE(w.replace(alive=w.alive.at[3].set(False)), 0).obs[0]
    assert at(obs, "ray0_none") == 1.0 and at(obs, "ray0_dist") == 1.0


def test_green_sees_the_fight_turned_half_a_circle():
    """A fight and its half-turn about the arena's centre with the teams swapped look the same to each side."""
    pos = {0: (30.0, 50.0), 1: (60.0, 120.0), 3: (70.0, 60.0), 4: (150.0, 100.0)}
    heading = {0: 0.3, 1: 2.0, 3: 4.0, 4: 5.5}
    w = fight(pos, heading)
    w = w.replace(vel=jnp.asarray(np.float32([[3, 1], [-2, 4], [0, 0], [1, -5], [6, 2], [0, 0]])),
                  cooldown=jnp.asarray([2, 0, 0, 5, 7, 0], jnp.int32))
    swap = np.array([3, 4, 5, 0, 1, 2])  # red slot k becomes green slot k and back
    size = np.float32([CFG.width, CFG.height])
    turned = w.replace(pos=jnp.asarray(np.where(np.asarray(w.alive)[:, None], size - np.asarray(w.pos), 0.0)[swap]),
                       vel=-w.vel[swap], heading=jnp.mod(w.heading + np.pi, 2 * np.pi)[swap], hp=w.hp[swap],
                       alive=w.alive[swap], cooldown=w.cooldown[swap], lucky=w.lucky[swap])
    for team in (0, 1):
        a, b = OBSERVE(w, team), OBSERVE(turned, 1 - team)
        np.testing.assert_allclose(np.asarray(a.obs), np.asarray(b.obs), atol=1e-5)
        np.testing.assert_allclose(np.asarray(a.state), np.asarray(b.state), atol=1e-5)
    assert at(OBSERVE(w, 1).obs[0], "x") == pytest.approx(1 - 70.0 / CFG.width)  # green 3, 130 m from the east wall


def test_enemies_behind_are_seen_one_step_in_five():
    w = fight({0: (40.0, 80.0), 3: (20.0, 80.0), 4: (60.0, 80.0), 5: (190.0, 80.0)})  # behind, ahead, out of range
    a = orders()
    many = jax.jit(jax.vmap(lambda k: OBSERVE(STEP(k, w, *a)[0], 0).obs[0]))(jax.random.split(KEY, 4000))
    behind, ahead, far = (at(many, f"enemy{e}_seen") for e in range(3))
    assert abs(behind.mean() - CFG.behind_chance) < 0.025  # 4 standard deviations of 4000 draws
    assert ahead.all() and not far.any()
    np.testing.assert_allclose(at(many, "enemy1_x"), 60.0 / CFG.width, atol=1e-5)
    assert (at(many, "enemy0_x")[behind == 0] == 0).all() and (at(many, "enemy2_hp") == 0).all()


# ----------------------------------------------------------------------------- shells
def test_shell_flies_ballistically_and_lands_where_the_formula_says():
    w = fight({0: (50.0, 80.0), 3: (190.0, 150.0)})
    th = math.radians(CFG.elevation)
    vh, vz, g, dt = CFG.muzzle_speed * math.cos(th), CFG.muzzle_speed * math.sin(th), CFG.gravity, CFG.dt
    flight = (vz + math.sqrt(vz * vz + 2 * g * CFG.barrel_height)) / g
    x0 = 50.0 + CFG.muzzle_offset
    assert ENV.shell_range == pytest.approx(CFG.muzzle_offset + vh * flight)
    boom = int(flight // dt)  # the step (from 0) within which it lands
    w, _ = STEP(KEY, w, *orders(fire=[0]))
    for k in range(boom + 2):
        if k:
            w, _ = STEP(KEY, w, *orders(fire=[0]))  # masked while reloading: ignored
        s = (k + 1) * dt
        if k < boom:
            assert bool(w.shell_live[0, 0]) and not bool(w.blast.any()), k
            z = CFG.barrel_height + vz * s - g * s * s / 2
            np.testing.assert_allclose(w.shell_pos[0, 0], [x0 + vh * s, 80.0, z], atol=2e-3)
        elif k == boom:
            assert bool(w.blast[0, 0]) and not bool(w.shell_live[0, 0])
            np.testing.assert_allclose(w.blast_pos[0, 0], [x0 + vh * flight, 80.0, 0.0], atol=2e-3)
    assert float(w.hp[0]) == CFG.full_hp  # 43 m away: out of its own blast
    assert int(w.shell_live.sum()) == 1  # the second shell, fired when the reload was over


def test_fire_is_allowed_once_every_reload_steps():
    w = fight({0: (50.0, 80.0), 3: (190.0, 150.0)})
    masks = []
    for _ in range(2 * CFG.reload_steps):
        w, _ = STEP(KEY, w, *orders(fire=[0]))
        masks.append(bool(OBSERVE(w, 0).action_mask[0, 1]))
    assert masks == ([False] * (CFG.reload_steps - 1) + [True]) * 2


def test_blast_damage_follows_eq_2_with_the_shooter_included():
    n2, slots = 2 * N, CFG.shell_slots
    blast = np.zeros((n2, slots), bool)
    blast[0, 1] = True
    where = np.zeros((n2, slots, 3), np.float32)
    where[0, 1] = (100.0, 80.0, 0.0)
    tanks = np.array([[100, 80], [104, 80], [100, 87.9], [109, 80], [97, 76], [100, 80]], np.float32)
    alive = np.array([True, True, True, True, True, False])
    hurt = np.asarray(ENV.damage(jnp.asarray(blast), jnp.asarray(where), jnp.asarray(tanks), jnp.asarray(alive)))
    d = np.array([0.0, 4.0, 7.9, 9.0, 5.0])
    expect = CFG.max_damage * np.maximum(CFG.blast_radius - d, 0) / CFG.blast_radius
    np.testing.assert_allclose(hurt[0, :5], expect, rtol=1e-5, atol=1e-4)  # slot 0 is the shooter itself
    assert hurt[0, 5] == 0 and (hurt[1:] == 0).all()  # dead tanks take nothing; nobody else fired


# ----------------------------------------------------------------------------- rewards, death, episode end
WALL_SHOT = {0: (194.0, 80.0)}  # red 0 fires into the east wall: the shell explodes at (200, 80) on step 2
NEAR_ENEMY = (196.0, 86.0)  # a green tank inside that blast, off the shell's path


def _wall_shot(w):
    """Red 0 fires on step 1; the shell hits the wall 3 m ahead of the muzzle during step 2."""
    w, out1 = STEP(KEY, w, *orders(fire=[0]))
    assert not bool(w.blast.any()) and all(float(np.abs(r).sum()) == 0 for r in out1.rewards)
    w, out2 = STEP(KEY, w, *orders())
    assert bool(w.blast[0, 0])
    np.testing.assert_allclose(w.blast_pos[0, 0, :2], [CFG.width, 80.0], atol=1e-3)
    return w, out2


def _blast(d):
    return CFG.max_damage * max(CFG.blast_radius - d, 0.0) / CFG.blast_radius


def test_a_hit_on_an_enemy_with_self_damage():
    w, out = _wall_shot(fight({**WALL_SHOT, 1: (100.0, 40.0), 3: NEAR_ENEMY, 4: (100.0, 140.0)}))
    self_hit, enemy_hit = _blast(6.0), _blast(math.hypot(4.0, 6.0))
    assert float(w.hp[0]) == pytest.approx(CFG.full_hp - self_hit, abs=1e-3)
    assert float(w.hp[3]) == pytest.approx(CFG.full_hp - enemy_hit, abs=1e-3)
    hp0 = (CFG.full_hp - self_hit) / CFG.full_hp
    red, green = np.asarray(out.rewards[0]), np.asarray(out.rewards[1])
    hit = 0.1 * enemy_hit / CFG.max_damage + 0.15 * hp0  # Table 3; hurting itself is no "teammate" term
    np.testing.assert_allclose(red, [hit, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(green, 0.0, atol=1e-6)
    info = jax.tree.map(float, out.info)
    assert info["hits"] == 1 and info["kills"] == 0 and info["friendly_damage"] == pytest.approx(self_hit, abs=1e-3)
    assert info["win"] == info["loss"] == info["tie"] == info["group_reward"] == 0
    assert not bool(out.terminated) and not bool(out.truncated)


def test_a_kill_that_wins_the_fight():
    w, out = _wall_shot(fight({**WALL_SHOT, 1: (100.0, 40.0), 3: NEAR_ENEMY}, hp={3: 3.0}))
    assert bool(out.terminated) and not bool(out.truncated)
    enemy_hit = _blast(math.hypot(4.0, 6.0))
    hp0, frac = (CFG.full_hp - _blast(6.0)) / CFG.full_hp, 2 / CFG.max_steps
    share = enemy_hit / CFG.max_damage
    group = 0.1 + 0.9 - 0.5 * (frac + 0.2 * (hp0 + 1.0))  # one kill, group wins (HP_Sum in FullHP units)
    red0 = (0.1 * share + 0.15 * hp0) + (0.15 * share + 0.2 * hp0) + 0.6 + 0.6 * hp0 * (1 - frac) + group
    red1 = 0.6 + 0.6 * 1.0 * (1 - frac) + group
    green3 = (-0.2 + 0.1 * frac) - 0.1 + (-0.8 + 0.5 * frac)  # killed, group failed, group fails
    np.testing.assert_allclose(np.asarray(out.rewards[0]), [red0, red1, 0.0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.rewards[1]), [green3, 0.0, 0.0], atol=1e-5)
    info = jax.tree.map(float, out.info)
    assert (info["win"], info["loss"], info["tie"], info["kills"], info["hits"]) == (1, 0, 0, 1, 1)
    assert info["group_reward"] == pytest.approx(group, abs=1e-5)
    assert not np.asarray(OBSERVE(w, 1).active).any()


def test_death_leaves_the_agent_mask():
    w = fight({**WALL_SHOT, 1: (100.0, 40.0), 3: (20.0, 140.0)}, hp={0: 10.0})
    state = Match(world=w, opponent=None)
    red = orders(fire=[0])[0]
    state, ts = ENV_STEP(KEY, state, red)
    state, ts = ENV_STEP(KEY, state, orders()[0])  # its own shell kills it
    frac = 2 / CFG.max_steps
    np.testing.assert_allclose(np.asarray(ts.reward), [-0.2 + 0.1 * frac, 0.0, 0.0], atol=1e-5)
    assert np.asarray(ts.active).tolist() == [False, True, False]
    assert np.asarray(ts.action_mask).tolist() == [[True, False], [True, True], [True, False]]
    assert (np.asarray(ts.obs)[0] == 0).all() and (np.asarray(ts.pos)[0] == 0).all()
    assert not bool(ts.done)
    mate = np.asarray(ts.obs)[1]
    assert at(mate, "mate0_hp") == 0 and at(mate, "mate0_x") == 0
    loud = {"drive": jnp.ones((N, 2), jnp.float32), "fire": jnp.ones(N, jnp.int32)}
    before = state.world
    state, ts = ENV_STEP(KEY, state, loud)  # a dead tank's actions are ignored; no reward after death
    assert float(ts.reward[0]) == 0
    np.testing.assert_array_equal(np.asarray(state.world.pos[0]), np.asarray(before.pos[0]))
    assert not bool(state.world.shell_live[0].any())


def test_time_limit_is_a_tie():
    for group_in_reward in (True, False):
        env = Swarm(opponent="idle", max_steps=3, group_in_reward=group_in_reward)
        step = jax.jit(env.step)
        state, ts = jax.jit(env.reset)(KEY)
        red = {"drive": jnp.tile(jnp.float32([STILL, 0.0]), (N, 1)), "fire": jnp.zeros(N, jnp.int32)}
        for t in range(1, 4):
            state, ts = step(jax.random.PRNGKey(t), state, red)
            assert bool(ts.truncated) == (t == 3) and not bool(ts.terminated)
        tie = -0.2 + 0.12 * 1.0
        assert float(ts.info["tie"]) == 1 and float(ts.info["group_reward"]) == pytest.approx(tie)
        np.testing.assert_allclose(np.asarray(ts.reward), tie if group_in_reward else 0.0, atol=1e-6)


# ----------------------------------------------------------------------------- opponents and pictures
def test_the_charge_opponent_closes_in_and_fires(tmp_path):
    env = Swarm(opponent="charge")
    w = fight({0: (100.0, 80.0), 3: (150.0, 80.0)}, heading={3: math.pi}, env=env)
    state = Match(world=w, opponent=None)
    step = jax.jit(env.step)
    red = {"drive": jnp.tile(jnp.float32([STILL, 0.0]), (N, 1)), "fire": jnp.zeros(N, jnp.int32)}
    states = [state]
    for _ in range(30):
        state, ts = step(KEY, state, red)
        states.append(state)
    assert float(state.world.hp[0]) < CFG.full_hp
    img = frame(env, states[3])
    assert img.dtype == np.uint8 and img.shape == (round(CFG.height * 3), round(CFG.width * 3), 3)
    assert (img == np.uint8([214, 48, 39])).all(-1).any() and (img == np.uint8([46, 160, 67])).all(-1).any()
    assert save_gif([frame(env, s) for s in states[:6]], tmp_path / "swarm.gif") >= 2


def test_registered_and_options_checked():
    assert "swarm" in envs_jax.list_envs() and isinstance(envs_jax.make("swarm"), Swarm)
    assert envs_jax.make("swarm", learner_team="green").learner_team == "green"
    with pytest.raises(ValueError, match="opponent"):
        Swarm(opponent="flee")
    with pytest.raises(ValueError, match="muzzle_offset"):
        Swarm(muzzle_offset=1.0)
    with pytest.raises(ValueError, match="unknown option"):
        Swarm(speed=3)


def test_self_play_with_a_policy_opponent():
    def apply_fn(params, obs, mask, key):  # the "policy": drive as the params say, always fire
        n = obs.shape[0]
        return {"drive": jnp.tile(params, (n, 1)), "fire": jnp.ones(n, jnp.int32)}

    env = Swarm(opponent=envs_jax.PolicyOpponent(apply_fn, jnp.float32([1.0, 0.0])))
    state, _ = jax.jit(env.reset)(KEY)
    red = {"drive": jnp.tile(jnp.float32([STILL, 0.0]), (N, 1)), "fire": jnp.zeros(N, jnp.int32)}
    step = jax.jit(env.step)
    start = np.asarray(state.world.pos[N:])
    state = env.with_opponent_params(state, jnp.float32([-1.0, 0.0]))  # backwards at 10 m/s, into the east wall
    state, _ = step(KEY, state, red)
    np.testing.assert_allclose(np.asarray(state.world.pos[N:, 0]),
                               np.minimum(start[:, 0] - 1.0 * np.cos(np.asarray(env.init_world(KEY).heading[N:])),
                                          CFG.width - CFG.tank_radius), atol=1e-3)
    assert int(state.world.shell_live[N:].sum()) == N  # every green tank fired
