"""The takeout platform's rules on hand-built layouts, and its drawn episodes.

A 10 x 10 map (an 8 x 8 board, cells 1..8) with restaurants r1 (2, 2), r2 (6, 3), r3 (3, 7), a 5 x 5
broadcast area and up to 3 agents per cell. Actions 0 up, 1 right, 2 down, 3 left. A hand-built state is
``env.init_state``'s with its agents, phases and orders replaced; only the agents it places are active.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import make
from envs_jax.grid import Bodies
from envs_jax.takeout import CARRYING, FREE, GUIDED

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
R1, R2, R3 = (2, 2), (6, 3), (3, 7)
STEP = -0.01


@pytest.fixture(scope="module")
def env():
    return make("takeout", map_size=10, n_agents=(1, 6), n_max=6, capacity=3, restaurants=(R1, R2, R3), view=2,
                n_orders=6, max_steps=30)


@pytest.fixture(scope="module")
def transition(env):
    return jax.jit(env.transition)


def craft(env, pos, phase=None, job=None, customer=None, orders=(), t=0):
    """Agents at ``pos`` ``{slot: (x, y)}`` (several may share a cell), with ``phase``, ``job`` and ``customer``
    ``{slot: ...}``; ``orders`` ``[(arrival, restaurant index, status)]`` padded to the world's ``n_orders`` with
    orders that never arrive; the episode is at step ``t``."""
    g, n_orders = env.grid, env.cfg.n_orders
    state = env.init_state(jax.random.PRNGKey(0))
    p, alive = np.zeros((g.n, 2), np.int32), np.zeros(g.n, bool)
    for s, xy in pos.items():
        p[s], alive[s] = xy, True
    m = jnp.asarray(g.base_map())
    m = m.at[jnp.where(jnp.asarray(alive), g.flat(jnp.asarray(p)), g.cells)].min(
        jnp.arange(g.n, dtype=m.dtype), mode="drop")
    bodies = Bodies(map=m, pos=jnp.asarray(p), hp=jnp.ones(g.n, jnp.float32), alive=jnp.asarray(alive),
                    kinds=state.bodies.kinds)

    def per_slot(d, fill, shape=()):
        a = np.full((g.n, *shape), fill, np.int32)
        for s, v in (d or {}).items():
            a[s] = v
        return jnp.asarray(a)

    rows = list(orders) + [(10_000, 0, 0)] * (n_orders - len(orders))
    arrival, source, status = (jnp.asarray(np.asarray(c, np.int32)) for c in zip(*rows, strict=True))
    per = jnp.zeros(len(env.restaurants), jnp.int32).at[source].add(1)
    return state.replace(bodies=bodies, phase=per_slot(phase, FREE), job=per_slot(job, -1),
                         customer=per_slot(customer, 0, (2,)), arrival=arrival, source=source, status=status,
                         per_restaurant=per, n_agents=jnp.asarray(len(pos), jnp.int32), t=jnp.asarray(t, jnp.int32))


def step(transition, state, moves, key=0):
    a = np.zeros(6, np.int32)
    for s, v in moves.items():
        a[s] = v
    state, out = transition(jax.random.PRNGKey(key), state, jnp.asarray(a))
    return state, out, np.asarray(out.reward)


def test_layout_of_the_world(env):
    state = env.init_state(jax.random.PRNGKey(3))
    kinds = np.asarray(env.grid.kind_cells(state.bodies.kinds, "restaurant"))
    assert {(int(x), int(y)) for y, x in zip(*np.nonzero(kinds), strict=True)} == {R1, R2, R3}
    assert env.obs_shape == (5, 5, 11) and env.num_actions == 4
    arrival = np.asarray(state.arrival)
    assert (np.diff(arrival) >= 0).all() and arrival.max() < env.window == 28


def test_broadcast_reaches_only_agents_in_the_area(env, transition):
    # an order arrives at r1 on this step; after the moves agent 0 is at (4, 4), inside r1's 5 x 5 area, and
    # agent 1 at (5, 2), one column outside it
    state = craft(env, {0: (5, 4), 1: (4, 2)}, orders=[(0, 0, 0)])
    state, out, r = step(transition, state, {0: LEFT, 1: RIGHT})
    assert np.asarray(state.bodies.pos)[:2].tolist() == [[4, 4], [5, 2]]
    assert np.asarray(state.phase)[:2].tolist() == [GUIDED, FREE]
    assert int(state.job[0]) == 0 and int(state.status[0]) == 2
    assert int(out.info["ordered"]) == 1
    np.testing.assert_allclose(r[:2], [STEP, STEP], atol=1e-6)


def test_an_order_with_nobody_in_the_area_waits(env, transition):
    state = craft(env, {0: (8, 8)}, orders=[(0, 0, 0)])
    state, _, _ = step(transition, state, {0: UP})
    assert int(state.phase[0]) == FREE and int(state.status[0]) == 1
    obs = np.asarray(env.observe(state).state)
    assert obs[-3] == pytest.approx(1 / 5)  # the global state counts the waiting order at r1


def test_the_nearest_free_agent_is_contracted_lowest_slot_on_a_tie(env, transition):
    # after the moves: slot 0 and slot 1 at distance 2 of r2 (6, 3), slot 2 at distance 1
    state = craft(env, {0: (7, 3), 1: (5, 3), 2: (6, 5)}, orders=[(0, 1, 1)])
    state, _, _ = step(transition, state, {0: UP, 1: UP, 2: UP})
    assert np.asarray(state.bodies.pos)[:3].tolist() == [[7, 2], [5, 2], [6, 4]]
    assert np.asarray(state.phase)[:3].tolist() == [FREE, FREE, GUIDED]
    state = craft(env, {0: (7, 3), 1: (5, 3)}, orders=[(0, 1, 1)])
    state, _, _ = step(transition, state, {0: UP, 1: UP})
    assert np.asarray(state.phase)[:2].tolist() == [GUIDED, FREE]


def test_a_busy_agent_is_not_contracted(env, transition):
    # slot 0 carries order 1 (customer far away) and ends next to r2; the free slot 1 is farther but gets order 0
    state = craft(env, {0: (6, 5), 1: (8, 4)}, phase={0: CARRYING}, job={0: 1}, customer={0: (1, 8)},
                  orders=[(0, 1, 1), (0, 2, 2)])
    state, _, _ = step(transition, state, {0: UP, 1: UP})
    assert np.asarray(state.phase)[:2].tolist() == [CARRYING, GUIDED]
    assert np.asarray(state.job)[:2].tolist() == [1, 0]


def test_one_contract_per_restaurant_per_step_oldest_order_first(env, transition):
    state = craft(env, {0: (3, 3), 1: (3, 4)}, orders=[(0, 0, 1), (0, 0, 1)])
    state, _, _ = step(transition, state, {0: LEFT, 1: LEFT})
    assert np.asarray(state.phase)[:2].tolist() == [GUIDED, FREE]
    assert int(state.job[0]) == 0 and np.asarray(state.status)[:2].tolist() == [2, 1]
    state, _, _ = step(transition, state, {0: RIGHT, 1: RIGHT})
    assert int(state.job[1]) == 1


def test_a_guided_agent_is_navigated_then_picks_up(env, transition):
    # slot 0 is guided to r1 (2, 2) from (4, 3): along x first, then y; its own actions are ignored
    state = craft(env, {0: (4, 3)}, phase={0: GUIDED}, job={0: 0}, orders=[(0, 0, 2)])
    mask = np.asarray(env.observe(state).action_mask[0])
    assert mask.tolist() == [False, False, False, True]  # only left
    rewards = []
    for _ in range(3):
        state, out, r = step(transition, state, {0: DOWN})
        rewards.append(r[0])
    assert tuple(np.asarray(state.bodies.pos[0])) == (2, 2)
    np.testing.assert_allclose(rewards, [STEP, STEP, STEP + 5.0], atol=1e-6)
    assert int(state.phase[0]) == CARRYING and int(out.info["picked"]) == 1
    customer = tuple(np.asarray(state.customer[0]).tolist())
    assert customer != R1 and all(1 <= v <= 8 for v in customer)
    obs = np.asarray(env.observe(state).obs[0])
    ch = env.channel
    assert obs[2, 2, ch("restaurant")] == 255 and obs[0, 0, ch("carrying")] == 255
    d = np.subtract(customer, R1)
    assert obs[0, 0, ch("target_right")] == int(max(d[0], 0) * 255 / 7)
    assert obs[0, 0, ch("target_up")] == int(max(-d[1], 0) * 255 / 7)


def test_pickup_at_once_when_contracted_on_the_restaurant(env, transition):
    state = craft(env, {0: (2, 3)}, orders=[(0, 0, 0)])
    state, _, r = step(transition, state, {0: UP})
    assert int(state.phase[0]) == CARRYING
    assert r[0] == pytest.approx(STEP + 5.0)


def test_delivery_rewards_and_frees_the_agent(env, transition):
    state = craft(env, {0: (5, 6)}, phase={0: CARRYING}, job={0: 1}, customer={0: (5, 7)},
                  orders=[(0, 2, 1), (0, 2, 2), (3, 0, 0)])
    obs = np.asarray(env.observe(state).obs[0])
    assert obs[3, 2, env.channel("customer")] == 255 and obs[:, :, env.channel("customer")].sum() == 255
    assert obs[0, 0, env.channel("target_down")] == int(255 / 7)
    state, out, r = step(transition, state, {0: DOWN}, key=1)
    assert r[0] == pytest.approx(STEP + 10.0)
    # delivered and contracted again at once: r3 (3, 7) is within reach of (5, 7) and has a waiting order
    assert int(state.status[1]) == 3 and int(state.phase[0]) == GUIDED and int(state.job[0]) == 0
    assert int(out.info["delivered"]) == 1 and int(out.info["order_steps"]) == 1
    assert float(out.info["completion"]) == pytest.approx(100 / 6)
    assert float(out.info["completion_r3"]) == pytest.approx(100 / 2)
    assert float(out.info["completion_r1"]) == 0.0
    assert float(out.info["completion_mean"]) == pytest.approx(100 / 2 / 3)


def test_bumping_the_border_costs_and_a_full_cell_refuses(env, transition):
    # three agents on (4, 4) (the cap); two more from (4, 5) and (3, 4) claim it, as does slot 5 from (5, 4)
    pos = {0: (4, 4), 1: (4, 4), 2: (4, 4), 3: (4, 5), 4: (1, 4)}
    state = craft(env, pos)
    state, out, r = step(transition, state, {3: UP, 4: LEFT})
    assert tuple(np.asarray(state.bodies.pos[3])) == (4, 5)  # the cell is full
    assert tuple(np.asarray(state.bodies.pos[4])) == (1, 4)  # the border
    np.testing.assert_allclose(r[3:5], [STEP, STEP - 0.1], atol=1e-6)
    state = craft(env, {0: (4, 4), 1: (4, 4), 2: (4, 5), 3: (3, 4), 4: (5, 4)})
    state, out, _ = step(transition, state, {0: DOWN, 1: LEFT, 2: UP, 3: RIGHT, 4: LEFT})
    # the two leavers do not make room this step: of the three claimants only slot 2 fits (the lowest)
    after = np.asarray(state.bodies.pos)[:5].tolist()
    assert after[2] == [4, 4] and after[3] == [3, 4] and after[4] == [5, 4]
    loc = np.asarray(out.info["locations"])
    assert loc[3, 3] == 1 and loc.sum() == 5 and loc.max() <= 3


def test_random_episodes_count_every_order(env):
    n = 8
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    state = jax.jit(jax.vmap(env.init_state))(keys)
    totals = {k: np.zeros(n) for k in ("ordered", "delivered", "completion", "picked")}

    @jax.jit
    def run(state, key):
        def body(c, k):
            s = c
            view = jax.vmap(env.observe)(s)
            a = jax.vmap(lambda kk, m: jax.random.categorical(kk, jnp.where(m, 0.0, -jnp.inf)))(
                jax.random.split(k, n), view.action_mask)
            s, out = jax.vmap(env.transition)(jax.random.split(k, n), s, a)
            return s, (out.info, out.reward, view.active)
        return jax.lax.scan(body, state, jax.random.split(key, env.max_steps))

    state, (info, reward, active) = run(state, jax.random.PRNGKey(6))
    for k in totals:
        totals[k] = np.asarray(info[k]).sum(0)
    assert (totals["ordered"] == 6).all()
    np.testing.assert_allclose(totals["completion"], 100 * totals["delivered"] / 6, rtol=1e-5)
    assert (totals["picked"] >= totals["delivered"]).all()
    np.testing.assert_array_equal(np.asarray(info["locations"]).sum((2, 3)), np.asarray(active).sum(-1))
    assert (np.asarray(info["locations"]).max() <= 3)
    inactive = ~np.asarray(active)
    assert (np.asarray(reward)[inactive] == 0).all()
    assert ((np.asarray(state.status) == 3).sum(-1) == totals["delivered"]).all()


def test_greedy_episodes_sum_the_location_map_until_each_episode_ends():
    from jaxmarl_lab.learners.evaluate import greedy_episodes

    env = make("takeout", map_size=8, n_agents=3, n_max=4, view=2, n_orders=5, max_steps=12)

    def act(ts, key, carry, first):
        return jax.random.categorical(key, jnp.where(ts.action_mask, 0.0, -jnp.inf)).astype(jnp.int32), carry

    out = jax.jit(lambda k: greedy_episodes(env, act, k, 5))(jax.random.PRNGKey(0))
    assert out["map/locations"].shape == (6, 6)
    assert float(out["map/locations"].sum()) == 5 * 3 * 12  # every agent on some cell at every step, no more
    assert out["completion"].shape == (5,)
    assert "map/locations" not in jax.jit(lambda k: greedy_episodes(env, act, k, 5, maps=False))(jax.random.PRNGKey(0))


def test_the_papers_world_holds_five_agents_per_cell():
    env = make("takeout")
    assert env.grid.capacity == 5 and env.obs_shape == (13, 13, 11) and len(env.restaurants) == 10
    # four agents on (10, 10) step right onto (11, 10) (one agent there: room for four); slots 4 and 5 step onto
    # (10, 10) from (10, 11) and (11, 10): the four leavers still count this step, so only the lower slot fits
    state = craft(env, {0: (10, 10), 1: (10, 10), 2: (10, 10), 3: (10, 10), 4: (10, 11), 5: (11, 10), 6: (1, 1)})
    a = np.zeros(12, np.int32)
    a[:4], a[4], a[5], a[6] = RIGHT, UP, LEFT, UP
    state, out = jax.jit(env.transition)(jax.random.PRNGKey(0), state, jnp.asarray(a))
    pos = np.asarray(state.bodies.pos)
    assert pos[:4].tolist() == [[11, 10]] * 4 and pos[4].tolist() == [10, 10] and pos[5].tolist() == [11, 10]
    assert pos[6].tolist() == [1, 1] and float(out.reward[6]) == pytest.approx(STEP - 0.1)
