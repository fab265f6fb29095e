"""Intersection rules as hand-built scenarios: driving, meta-actions, collisions, arrival, rewards, the observation,
the time limit, destinations, traffic, batching and pictures.

The contract test (``test_contract.py``) checks the world against the environment protocol; the parity test
(``test_intersection_parity.py``) checks trajectories and rewards against highway-env itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax
from envs_jax.intersection import (
    FASTER,
    IDLE,
    LANES,
    ROUTE_BY_GOAL,
    ROUTE_BY_TURN,
    SLOWER,
    Intersection,
    lane_heading,
    lane_position,
)
from envs_jax.render import frame

LEFT, RIGHT, STRAIGHT = 1, 0, 2  # turn indices of ROUTE_BY_TURN


def route(origin: int, turn: int) -> list[int]:
    return ROUTE_BY_TURN[origin, turn].tolist()


def scene(env: Intersection, cars: dict[int, dict]) -> object:
    """A hand-built state: ``{slot: dict(route, seg=0, s, speed, target=speed)}``, the car on lane ``route[seg]``
    at ``s`` metres along it, aligned with it; unlisted slots are empty."""
    st = env.init_state(jax.random.PRNGKey(0))
    n = env.n_vehicles
    pos, heading, speed, target = np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n)
    routes, seg, present = np.zeros((n, 3), np.int32), np.zeros(n, np.int32), np.zeros(n, bool)
    for slot, c in cars.items():
        k = c.get("seg", 0)
        lane = jnp.asarray(c["route"][k])
        pos[slot] = np.asarray(lane_position(lane, jnp.asarray(float(c["s"]))))
        heading[slot] = float(lane_heading(lane, jnp.asarray(float(c["s"]))))
        speed[slot], target[slot] = c["speed"], c.get("target", c["speed"])
        routes[slot], seg[slot], present[slot] = c["route"], k, True
    f = jnp.asarray
    return st.replace(pos=f(pos, st.pos.dtype), heading=f(heading, st.heading.dtype), speed=f(speed, st.speed.dtype),
                      target_speed=f(target, st.speed.dtype), route=f(routes), seg=f(seg), present=f(present),
                      born=jnp.arange(n, dtype=jnp.int32), births=jnp.asarray(n, jnp.int32))


def acts(*a: int) -> jax.Array:
    return jnp.asarray(a, jnp.int32)


@pytest.fixture(scope="module")
def env():
    return envs_jax.make("intersection")


@pytest.fixture(scope="module")
def env5():
    return envs_jax.make("intersection", policy_frequency=5)


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def step5(env5):
    return jax.jit(env5.step)


def test_registered_with_its_spaces(env, env5):
    assert "intersection" in envs_jax.list_envs()
    assert (env.n_max, env.num_actions, env.obs_shape, env.max_steps, env.agent_range) == (4, 3, (15, 7), 13, (4, 4))
    assert env5.max_steps == 65 and env5.frames == 3 and env.frames == 15
    assert env.obs_channels == ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
    assert env.state_shape == (4 * 7,) and env.n_others == 0  # the paper's world: four agents, no traffic
    assert envs_jax.make("intersection", duration=2.5, policy_frequency=5).max_steps == 13
    assert envs_jax.make("intersection", max_steps=7).max_steps == 7


def test_the_road_is_highway_envs():
    # incoming lane of approach 0 (south): from (2, 111) to (2, 11); its left turn: radius 13 about (-11, 11)
    np.testing.assert_allclose(LANES.start[0], [2, 111], atol=1e-12)
    assert LANES.length[0] == pytest.approx(100) and LANES.length[3] == pytest.approx(22)
    assert LANES.length[1] == pytest.approx(9 * np.pi / 2) and LANES.length[2] == pytest.approx(13 * np.pi / 2)
    np.testing.assert_allclose(LANES.center[2], [-11, 11], atol=1e-12)
    # priorities: vertical straight/right 1, horizontal 3, left turns one less
    assert LANES.priority[[0, 1, 2, 3]].tolist() == [1, 1, 0, 1]
    assert LANES.priority[[5, 6, 7, 8]].tolist() == [3, 3, 2, 3]
    # a route's lanes join up: each ends where the next begins
    for r in ROUTE_BY_TURN.reshape(-1, 3):
        for a, b in zip(r[:-1], r[1:], strict=True):
            end = np.asarray(lane_position(jnp.asarray(a), jnp.asarray(float(LANES.length[a]))))
            np.testing.assert_allclose(end, np.asarray(lane_position(jnp.asarray(b), jnp.asarray(0.0))), atol=1e-4)


def test_a_car_at_its_target_speed_covers_speed_times_dt(env, env5, step, step5):
    car = dict(route=route(0, STRAIGHT), s=20.0, speed=9.0)  # heading north (-y) on the south approach
    for e, stp, seconds in ((env, step, 1.0), (env5, step5, 0.2)):
        st = scene(e, {0: car})
        before = np.asarray(st.pos[0])
        for k in range(3):
            st, ts = stp(jax.random.PRNGKey(k), st, acts(IDLE, IDLE, IDLE, IDLE))
            np.testing.assert_allclose(np.asarray(st.pos[0]), before + [0, -9.0 * seconds * (k + 1)], atol=2e-4)
        assert float(st.speed[0]) == pytest.approx(9.0) and float(st.heading[0]) == pytest.approx(-np.pi / 2)


def test_faster_and_slower_step_the_target_speed_from_the_current_speed(env5, step5):
    # highway-env: index = round((v - 0) / (9 - 0) * 2), then +-1, clipped to (0, 4.5, 9)
    cases = [(10.0, SLOWER, 4.5), (10.0, FASTER, 9.0), (9.0, IDLE, 9.0), (4.4, SLOWER, 0.0), (5.0, FASTER, 9.0),
             (2.0, FASTER, 4.5), (0.0, SLOWER, 0.0), (7.0, SLOWER, 4.5)]
    for speed, action, want in cases:
        st = scene(env5, {0: dict(route=route(0, LEFT), s=10.0, speed=speed, target=9.0)})
        st, _ = step5(jax.random.PRNGKey(0), st, acts(action, IDLE, IDLE, IDLE))
        assert float(st.target_speed[0]) == pytest.approx(want), (speed, action)
    # the speed tracks the target with a = (v* - v) / 0.6 on every substep
    st = scene(env5, {0: dict(route=route(0, LEFT), s=10.0, speed=9.0)})
    st, _ = step5(jax.random.PRNGKey(0), st, acts(SLOWER, IDLE, IDLE, IDLE))
    v = 9.0
    for _ in range(3):
        v += (4.5 - v) / 0.6 / 15
    assert float(st.speed[0]) == pytest.approx(v, abs=1e-5)


def test_cars_that_collide_both_leave_with_the_collision_penalty_and_the_episode_goes_on(env, step):
    # agent 0 northbound and agent 1 eastbound, both 6 m from the crossing point (2, 2) at 6 m/s: they meet
    st = scene(env, {0: dict(route=route(0, STRAIGHT), seg=1, s=3.0, speed=6.0),
                     1: dict(route=route(1, STRAIGHT), seg=1, s=7.0, speed=6.0),
                     2: dict(route=route(2, LEFT), s=10.0, speed=9.0)})
    np.testing.assert_allclose(np.asarray(st.pos[:2]), [[2, 8], [-4, 2]], atol=1e-5)
    st, ts = step(jax.random.PRNGKey(0), st, acts(IDLE, IDLE, IDLE, IDLE))
    assert ts.reward.tolist()[:2] == [-5.0, -5.0]  # below 7 m/s: no speed reward
    assert ts.active.tolist() == [False, False, True, False]
    assert int(ts.info["crashed"]) == 2 and int(ts.info["arrived"]) == 0
    assert not bool(ts.terminated) and not bool(ts.truncated)
    assert (np.asarray(ts.obs[:2]) == 0).all() and (np.asarray(ts.obs[2, 1:]) == 0).all()  # nobody sees them
    # a crash at speed keeps the speed term: -5 + 1 (highway-env's sum)
    st = scene(env, {0: dict(route=route(0, STRAIGHT), seg=1, s=3.0, speed=9.0),
                     1: dict(route=route(1, STRAIGHT), seg=1, s=2.5, speed=9.0)})
    st2, ts = step(jax.random.PRNGKey(0), st, acts(FASTER, FASTER, IDLE, IDLE))
    assert int(ts.info["crashed"]) == 2 and bool(ts.terminated)  # nobody left
    assert int(ts.info["success"]) == 0  # the episode ended with crashes
    assert (np.asarray(ts.reward[:2]) < -4).all() and (np.asarray(ts.reward[:2]) >= -5).all()


def test_success_marks_the_last_step_of_an_episode_without_a_crash(env5, step5):
    exit_lane = dict(route=route(0, LEFT), seg=2)
    st = scene(env5, {0: {**exit_lane, "s": 20.0, "speed": 9.0}})  # the only car: 5 m before it arrives
    st, ts = step5(jax.random.PRNGKey(0), st, acts(IDLE, IDLE, IDLE, IDLE))
    assert int(ts.info["success"]) == 0 and not bool(ts.terminated)  # the episode goes on
    while not bool(ts.terminated):
        st, ts = step5(jax.random.PRNGKey(0), st, acts(IDLE, IDLE, IDLE, IDLE))
    assert int(ts.info["arrived"]) == 1 and int(ts.info["success"]) == 1  # it arrived: nobody crashed


def test_arriving_pays_the_arrived_reward_and_the_car_leaves(env5, step5):
    # 25 m along an exit lane counts as arrived; at 9 m/s one 0.2 s decision covers 1.8 m
    exit_lane = dict(route=route(0, LEFT), seg=2)
    st = scene(env5, {0: {**exit_lane, "s": 23.5, "speed": 9.0}, 1: {**exit_lane, "s": 10.0, "speed": 9.0}})
    st, ts = step5(jax.random.PRNGKey(0), st, acts(IDLE, IDLE, IDLE, IDLE))
    assert ts.reward.tolist()[:2] == pytest.approx([1.0, 1.0])  # arrived / at full speed: both 1
    assert ts.active.tolist()[:2] == [False, True] and int(ts.info["arrived"]) == 1
    st = scene(env5, {0: {**exit_lane, "s": 23.5, "speed": 2.0}})
    st, ts = step5(jax.random.PRNGKey(0), st, acts(SLOWER, IDLE, IDLE, IDLE))
    assert float(ts.reward[0]) == 0.0 and bool(ts.active[0])  # 24 m: not there yet, too slow for the speed term
    steps = 0
    while bool(ts.active[0]) and steps < 10:
        st, ts = step5(jax.random.PRNGKey(0), st, acts(FASTER, IDLE, IDLE, IDLE))
        steps += 1
    assert steps > 1 and float(ts.reward[0]) == 1.0 and bool(ts.terminated)


def test_the_high_speed_reward_is_linear_over_its_range(env5, step5):
    speeds = [6.0, 7.0, 8.0, 8.5, 9.0, 10.0]
    cars = {i: dict(route=route(i, STRAIGHT), s=10.0, speed=v) for i, v in enumerate(speeds[:4])}
    _, ts = step5(jax.random.PRNGKey(0), scene(env5, cars), acts(IDLE, IDLE, IDLE, IDLE))
    np.testing.assert_allclose(np.asarray(ts.reward), [0.0, 0.0, 0.5, 0.75], atol=1e-5)
    cars = {i: dict(route=route(i, STRAIGHT), s=10.0, speed=v) for i, v in enumerate(speeds[2:])}
    _, ts = step5(jax.random.PRNGKey(0), scene(env5, cars), acts(IDLE, IDLE, IDLE, IDLE))
    np.testing.assert_allclose(np.asarray(ts.reward), [0.5, 0.75, 1.0, 1.0], atol=1e-5)
    # the updated PPO's reward: 0.1 over [4.5, 9] m/s; normalised rewards map [-5, 1] to [0, 1]
    e = envs_jax.make("intersection", policy_frequency=5, reward_speed_range=(4.5, 9.0), high_speed_reward=0.1)
    cars = {0: dict(route=route(0, STRAIGHT), s=10.0, speed=6.75)}
    _, ts = jax.jit(e.step)(jax.random.PRNGKey(0), scene(e, cars), acts(IDLE, IDLE, IDLE, IDLE))
    assert float(ts.reward[0]) == pytest.approx(0.05, abs=1e-5)
    e = envs_jax.make("intersection", policy_frequency=5, normalize_reward=True)
    cars = {0: dict(route=route(0, STRAIGHT), s=10.0, speed=8.0)}
    _, ts = jax.jit(e.step)(jax.random.PRNGKey(0), scene(e, cars), acts(IDLE, IDLE, IDLE, IDLE))
    assert float(ts.reward[0]) == pytest.approx((0.5 + 5) / 6, abs=1e-5) and float(ts.reward[1]) == 0.0


def test_the_observation_scales_and_orders_the_cars_nearest_first(env):
    e = envs_jax.make("intersection", n_agents=5, n_max=5)
    south = route(0, LEFT)
    # agent 0 at 50 m along the south approach, (2, 61); others ahead, just behind, and too far behind
    st = scene(e, {0: dict(route=south, s=50.0, speed=9.0), 1: dict(route=south, s=80.0, speed=4.0),
                   2: dict(route=south, s=60.0, speed=0.0), 3: dict(route=south, s=45.0, speed=8.0),
                   4: dict(route=south, s=30.0, speed=9.0)})
    obs = np.asarray(e.observe(st).obs)
    assert obs.shape == (5, 15, 7) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0, 0], [1, 0.02, 0.61, 0, -0.45, 0, -1], atol=1e-6)  # x/100, y/100, v/20
    # nearest first by along-lane distance: 3 (5 m behind), 2 (10 m ahead), 1 (30 m); 4 is 20 m behind: unseen
    np.testing.assert_allclose(obs[0, 1:4, 2], [0.66, 0.51, 0.31], atol=1e-6)
    np.testing.assert_allclose(obs[0, 1:4, 4], [-0.4, 0.0, -0.2], atol=1e-6)
    assert (obs[0, 4:] == 0).all() and obs[0, :4, 0].tolist() == [1, 1, 1, 1]
    # agent 4, at the back, sees everyone ahead, nearest first
    np.testing.assert_allclose(obs[4, 1:5, 2], [0.66, 0.61, 0.51, 0.31], atol=1e-6)
    # positions and speeds are clipped to [-1, 1] (100 m, 20 m/s)
    far = scene(e, {0: dict(route=route(1, LEFT), s=0.0, speed=25.0)})  # 111 m west
    np.testing.assert_allclose(np.asarray(e.observe(far).obs[0, 0]), [1, -1, 0.02, 1, 0, 1, 0], atol=1e-6)
    # relative coordinates for the other rows, absolute for the agent's own
    rel = envs_jax.make("intersection", n_agents=5, n_max=5, absolute=False)
    obs = np.asarray(rel.observe(st).obs)
    np.testing.assert_allclose(obs[0, 0, 2], 0.61, atol=1e-6)
    np.testing.assert_allclose(obs[0, 1:4, 2], [0.05, -0.1, -0.3], atol=1e-6)


def test_shuffled_order_permutes_the_other_rows():
    e = envs_jax.make("intersection", order="shuffled")
    st = scene(e, {i: dict(route=route(i, LEFT), s=50.0, speed=9.0) for i in range(4)})
    sorted_obs = np.asarray(envs_jax.make("intersection").observe(st).obs)
    seen = set()
    for k in range(6):
        obs = np.asarray(e.observe(st.replace(perm=e._perm(jax.random.PRNGKey(k)))).obs)
        np.testing.assert_array_equal(obs[:, 0], sorted_obs[:, 0])
        for i in range(4):  # the same rows, another order
            assert sorted(map(tuple, obs[i, 1:])) == sorted(map(tuple, sorted_obs[i, 1:]))
        seen.add(obs.tobytes())
    assert len(seen) > 1


def test_inactive_slots_see_nothing_and_may_only_idle(env):
    e = envs_jax.make("intersection", n_agents=2, n_max=4)
    _, ts = e.reset(jax.random.PRNGKey(0))
    assert ts.active.tolist() == [True, True, False, False]
    assert (np.asarray(ts.obs[2:]) == 0).all() and (np.asarray(ts.obs[:2, 2:]) == 0).all()
    assert ts.action_mask.tolist() == [[True] * 3, [True] * 3, [False, True, False], [False, True, False]]
    assert ts.state.shape == (4 * 7,) and ts.pos.shape == (4, 2) and (np.asarray(ts.pos[2:]) == 0).all()


def test_episodes_are_truncated_after_duration_times_policy_frequency_decisions(env, env5):
    for e, steps in ((env, 13), (env5, 65)):
        e1 = envs_jax.make("intersection", n_agents=1, policy_frequency=e.cfg.policy_frequency)
        state, _ = e1.reset(jax.random.PRNGKey(0))

        def body(s, k, e1=e1):
            s, ts = e1.step(k, s, acts(SLOWER, IDLE, IDLE, IDLE))  # stop before the junction
            return s, (ts.truncated, ts.terminated, ts.active[0])

        _, (trunc, term, active) = jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), steps))
        assert np.flatnonzero(np.asarray(trunc)).tolist() == [steps - 1] and not np.asarray(term).any()
        assert np.asarray(active).all()


def test_destinations_follow_highway_envs_routes():
    # "o1" (highway-env's default) for four agents: 0 turns left, 1 right (its breadth-first path), 2 right, 3 straight
    assert ROUTE_BY_GOAL[:, 1].tolist() == [route(0, LEFT), route(1, RIGHT), route(2, RIGHT), route(3, STRAIGHT)]
    st = envs_jax.make("intersection").init_state(jax.random.PRNGKey(0))
    assert np.asarray(st.route).tolist() == ROUTE_BY_GOAL[:, 1].tolist()
    st = envs_jax.make("intersection", destination="left").init_state(jax.random.PRNGKey(0))
    assert np.asarray(st.route).tolist() == [route(i, LEFT) for i in range(4)]
    e = envs_jax.make("intersection", destination="random")
    routes = np.asarray(jax.jit(jax.vmap(e.init_state))(jax.random.split(jax.random.PRNGKey(0), 64)).route)
    allowed = [[ROUTE_BY_GOAL[i, g].tolist() for g in (1, 2, 3)] for i in range(4)]
    assert all(routes[b, i].tolist() in allowed[i] for b in range(64) for i in range(4))
    assert len({routes[b, 0].tobytes() for b in range(64)}) == 3  # o1, o2, o3: left, straight, right


def test_starts_follow_highway_env_and_a_batch_draws_different_episodes(env):
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    states, ts = jax.jit(jax.vmap(env.reset))(keys)
    pos = np.asarray(states.pos)
    # agent 0 on the south approach, x = 2, 60 + 5 N(1, 1) m along it: y = 111 - s
    assert np.allclose(pos[:, 0, 0], 2.0) and len(set(pos[:, 0, 1].round(3))) == 16
    s = 111 - pos[:, :, 1][:, 0]
    assert 40 < s.min() and s.max() < 95
    np.testing.assert_allclose(np.asarray(states.speed), 10.0)
    np.testing.assert_allclose(np.asarray(states.target_speed), 9.0)
    acts_b = jax.random.randint(jax.random.PRNGKey(4), (16, 4), 0, 3)
    skeys = jax.random.split(jax.random.PRNGKey(5), 16)
    states2, ts2 = jax.jit(jax.vmap(env.step))(skeys, states, acts_b)
    for b in (0, 7):
        s1, t1 = jax.jit(env.step)(skeys[b], jax.tree.map(lambda x, b=b: x[b], states), acts_b[b])
        np.testing.assert_array_equal(np.asarray(t1.obs), np.asarray(ts2.obs[b]))
        np.testing.assert_array_equal(np.asarray(s1.pos), np.asarray(states2.pos[b]))


def test_traffic_spawns_other_cars_away_from_the_agents_that_follow_idm():
    e = envs_jax.make("intersection", n_agents=1, n_max=1, initial_vehicle_count=10, spawn_probability=0.6)
    assert e.n_others == 9 + 1 + 16 and e.challenger
    states, ts = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
    present = np.asarray(states.present)
    assert present[:, 0].all() and present[:, 1:].sum(1).min() >= 3
    gap = np.linalg.norm(np.asarray(states.pos[:, 1:]) - np.asarray(states.pos[:, :1]), axis=-1)
    assert (gap[present[:, 1:]] >= 20).all()  # nobody within 20 m of the agent
    assert (np.asarray(ts.obs[:, 0, 1:, 0]).sum(1) >= 1).all()  # and the agent sees some of them
    # an IDM car 30 m behind a stopped agent on the same lane stops behind it
    e = envs_jax.make("intersection", n_agents=1, n_max=1, max_others=1, policy_frequency=5)
    st = scene(e, {0: dict(route=route(0, LEFT), s=60.0, speed=0.0, target=0.0),
                   1: dict(route=route(0, LEFT), s=30.0, speed=8.0)})
    step = jax.jit(e.step)
    for k in range(40):
        st, ts = step(jax.random.PRNGKey(k), st, acts(IDLE))
    assert int(ts.info["crashed"]) == 0 and bool(st.present[1]) and float(st.speed[1]) < 0.5
    assert 45 < 111 - float(st.pos[1, 1]) < 60 - 5  # stopped a jam distance behind
    # spawning fills free slots over time
    e = envs_jax.make("intersection", n_agents=1, n_max=1, spawn_probability=1.0, max_others=4)
    st, _ = e.reset(jax.random.PRNGKey(1))
    step = jax.jit(e.step)
    for k in range(8):
        st, _ = step(jax.random.PRNGKey(k), st, acts(SLOWER))
    assert int(np.asarray(st.present[1:]).sum()) >= 2


def test_traffic_runs_batched_agree_with_single_runs():
    # to float rounding: XLA may fuse the batched program's multiply-adds differently
    e = envs_jax.make("intersection", n_agents=(1, 2), n_max=2, policy_frequency=5, initial_vehicle_count=4,
                      spawn_probability=0.5, max_others=6)
    keys = jax.random.split(jax.random.PRNGKey(2), 8)
    states, ts = jax.jit(jax.vmap(e.reset))(keys)
    actions = jax.random.randint(jax.random.PRNGKey(3), (8, 2), 0, 3)
    states, ts = jax.jit(jax.vmap(e.step))(keys, states, actions)
    reset, step = jax.jit(e.reset), jax.jit(e.step)
    for b in range(8):
        s, t = step(keys[b], reset(keys[b])[0], actions[b])
        assert np.array_equal(np.asarray(s.present), np.asarray(states.present[b]))
        np.testing.assert_allclose(np.asarray(s.pos), np.asarray(states.pos[b]), atol=1e-3)
        np.testing.assert_allclose(np.asarray(t.obs), np.asarray(ts.obs[b]), atol=1e-5)


def test_pictures_draw_the_road_and_the_cars():
    e = envs_jax.make("intersection", n_agents=2, n_max=3)
    st = scene(e, {0: dict(route=route(0, LEFT), s=80.0, speed=9.0), 1: dict(route=route(1, LEFT), s=80.0, speed=9.0)})
    img = frame(e, st)
    assert img.dtype == np.uint8 and img.shape == (384, 384, 3)

    def at(x, y):
        return tuple(img[int((y + 64) * 3), int((x + 64) * 3)])

    assert at(2, 31) == e.AGENT_COLOURS[0] and at(-31, 2) == e.AGENT_COLOURS[1]
    assert at(2, 50) == e.ROAD and at(30, 30) == e.GROUND
    stats = envs_jax.EpisodeStats(envs_jax.AutoReset(e))
    s, _ = stats.reset(jax.random.PRNGKey(0))
    assert frame(stats, s).shape == img.shape  # wrapped worlds and their states too
    with pytest.raises(ValueError, match="batched"):
        e.draw(jax.jit(jax.vmap(e.init_state))(jax.random.split(jax.random.PRNGKey(0), 2)))


@pytest.mark.parametrize("bad", [dict(destination="o4"), dict(policy_frequency=4), dict(order="random"),
                                 dict(target_speeds=(9.0, 4.5)), dict(reward_speed_range=(9.0, 7.0)),
                                 dict(spawn_probability=1.5), dict(n_agents=5), dict(vehicles_count=0),
                                 dict(max_others=-1), dict(bogus=1)])
def test_bad_configs_are_rejected(bad):
    with pytest.raises(ValueError):
        envs_jax.make("intersection", **bad)
