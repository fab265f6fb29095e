"""The intersection world against highway-env 1.10.1 itself (skipped without ``highway_env``).

highway-env is reset with a fixed seed; its vehicles (positions, headings, speeds, target speeds, routes, the lane
each follows, IDM exponents, the regulation clock, the order of its vehicle list) are copied into our state; then
both play the same action sequences and we compare, per decision, every vehicle's x, y, heading and speed, every
agent's reward (``info["agents_rewards"]``) and, while no agent has left, the observations. We stop where
highway-env's episode ends (its first crash, all arrived, or the time limit); agents that left our world (crashed
or arrived, which highway-env keeps on the road) are no longer compared.

Tolerances achieved (our world in float64 under ``jax.enable_x64`` / in its default float32):

* the paper's world (4 agents, no traffic, 1 and 5 Hz): positions 1e-13 / 3e-5 m, headings 1e-14 / 3e-6 rad,
  speeds 1e-14 / 4e-6 m/s, rewards 1e-7 / 6e-7 (rewards are float32), observations 1e-16 / 2e-6; asserted at
  1e-9 / 1e-4 m, 1e-9 / 1e-5 rad, m/s, 1e-6 / 1e-5 for rewards and observations;
* traffic (1 agent, 10 initial IDM vehicles with yielding, no spawning as spawns draw random numbers): positions
  1e-14 m in float64, asserted at 1e-9;
* a car that brakes to a near stop makes highway-env's steering controller ill-conditioned (it divides by the
  speed), so rounding grows there: on a straight lane 1e-14 m in float64 but 1e-2 m in float32 (the stopped car
  wobbles by a centimetre), inside a turn 3e-6 m in float64 and metres in float32. The "stops" policy (stops on
  straight lanes) is therefore compared in float64 only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("highway_env")
from highway_env.envs.intersection_env import IntersectionEnv, MultiAgentIntersectionEnv  # noqa: E402

from envs_jax.intersection import ROUTE_BY_GOAL, Intersection  # noqa: E402

# intersection-v0's observation and actions for every agent (the multi-agent env's defaults are bare ones)
OBSERVATION = {"type": "Kinematics", "vehicles_count": 15, "features": ["presence", "x", "y", "vx", "vy", "cos_h",
               "sin_h"], "features_range": {"x": [-100, 100], "y": [-100, 100], "vx": [-20, 20], "vy": [-20, 20]},
               "absolute": True, "flatten": False, "observe_intentions": False}
ACTION = {"type": "DiscreteMetaAction", "longitudinal": True, "lateral": False, "target_speeds": [0, 4.5, 9]}

POLICIES = {  # decision k -> the four agents' actions (0 SLOWER, 1 IDLE, 2 FASTER)
    "idle": lambda k: [1, 1, 1, 1],
    "switch": lambda k: [[0, 1, 2, 1][(k + i) % 4] for i in range(4)],  # between 4.5 and 9 m/s
    "mixed": lambda k: [0 if k == 0 else 1, 1, 0 if k == 1 else 1, 2],
    "stops": lambda k: [0, 2, 1, 0] if k % 3 == 0 else [1, 1, 2, 0],  # agents 0 and 3 stop before the junction
}
TOL = {True: dict(pos=1e-9, heading=1e-9, speed=1e-9, reward=1e-6, obs=1e-6),
       False: dict(pos=1e-4, heading=1e-5, speed=1e-5, reward=1e-5, obs=1e-5)}


def highway(policy_frequency: int, agents: int = 4, initial: int = 0):
    if agents == 1:
        return IntersectionEnv(config={"observation": OBSERVATION, "action": ACTION, "controlled_vehicles": 1,
                                       "initial_vehicle_count": initial, "spawn_probability": 0,
                                       "policy_frequency": policy_frequency})
    return MultiAgentIntersectionEnv(config={
        "observation": {"type": "MultiAgentObservation", "observation_config": OBSERVATION},
        "action": {"type": "MultiAgentAction", "action_config": ACTION}, "controlled_vehicles": agents,
        "initial_vehicle_count": initial, "spawn_probability": 0, "policy_frequency": policy_frequency})


def lane_id(index: tuple) -> int:
    """Our lane id of a highway-env lane index (corner c: incoming 5c, right 5c+1, left 5c+2, straight 5c+3)."""
    start, end, _ = index
    c, k = int(start[-1]), int(end[-1])
    if start.startswith("o"):
        return 5 * c
    if start.startswith("ir"):
        return 5 * c + 1 + [(c - 1) % 4, (c + 1) % 4, (c + 2) % 4].index(k)
    return 5 * ((c + 1) % 4) + 4  # the exit lane il_c -> o_c


def copy_state(env: Intersection, hw) -> tuple[object, list]:
    """Our state holding highway-env's vehicles: its agents in our agent slots, its other vehicles after them."""
    agents = list(hw.controlled_vehicles)
    others = [v for v in hw.road.vehicles if v not in agents]
    slots = agents + [None] * (env.n_max - len(agents)) + others
    slots += [None] * (env.n_vehicles - len(slots))
    n = env.n_vehicles
    pos, heading, speed, target = np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n)
    route, seg, present = np.zeros((n, 3), np.int32), np.zeros(n, np.int32), np.zeros(n, bool)
    delta, yielding, born = np.full(n, 4.0), np.zeros(n, bool), np.zeros(n, np.int32)
    for i, v in enumerate(slots):
        if v is None:
            continue
        lanes = [lane_id(x) for x in v.route]  # what is left of its route: the followed lane first
        k = 0
        while len(lanes) < 3:  # the lanes already driven (behind an exit lane: unknown and unused, the exit itself)
            lanes, k = [lanes[0] if lanes[0] % 5 == 4 else lanes[0] - lanes[0] % 5, *lanes], k + 1
        pos[i], heading[i], speed[i], target[i] = v.position, v.heading, v.speed, v.target_speed
        route[i], seg[i], present[i] = lanes[:3], k, True
        delta[i], yielding[i] = getattr(v, "DELTA", 4.0), getattr(v, "is_yielding", False)
        born[i] = hw.road.vehicles.index(v)
        assert lane_id(v.target_lane_index) == route[i, seg[i]]
    st = jax.jit(env.init_state)(jax.random.PRNGKey(0))  # one program, not op by op
    f = jnp.asarray
    st = st.replace(pos=f(pos, st.pos.dtype), heading=f(heading, st.pos.dtype), speed=f(speed, st.pos.dtype),
                    target_speed=f(target, st.pos.dtype), route=f(route), seg=f(seg), present=f(present),
                    delta=f(delta, st.pos.dtype), yielding=f(yielding), born=f(born),
                    births=f(len(hw.road.vehicles), jnp.int32), road_steps=f(hw.road.steps, jnp.int32))
    return st, slots


def compare(env: Intersection, hw, seed: int, policy) -> dict:
    """Reset highway-env with ``seed``, copy it, play ``policy`` in both: the largest differences (and checks of
    who left and why)."""
    obs_hw, _ = hw.reset(seed=seed)
    st, slots = copy_state(env, hw)
    step = jax.jit(env.step)
    agents = len(hw.controlled_vehicles)
    worst = dict(pos=0.0, heading=0.0, speed=0.0, reward=0.0, obs=0.0)

    def observations(o):
        return np.stack(o) if isinstance(o, tuple) else np.asarray(o)[None]

    worst["obs"] = float(np.abs(np.asarray(jax.jit(env.observe)(st).obs[:agents]) - observations(obs_hw)).max())
    for k in range(env.max_steps):
        a = policy(k)[:agents]
        obs_hw, _, terminated, truncated, info = hw.step(tuple(a) if agents > 1 else a[0])
        rewards_hw = info["agents_rewards"]
        acting = np.asarray(st.present)
        st, ts = step(jax.random.PRNGKey(k), st, jnp.asarray(a + [1] * (env.n_max - agents), jnp.int32))
        now, out = jax.device_get((st, ts))  # read on the host: indexing device arrays compiles a program each
        for i, v in enumerate(slots):
            if v is None or not acting[i]:
                continue
            worst["pos"] = max(worst["pos"], float(np.abs(now.pos[i] - v.position).max()))
            worst["heading"] = max(worst["heading"], abs(float(now.heading[i]) - v.heading))
            worst["speed"] = max(worst["speed"], abs(float(now.speed[i]) - v.speed))
            if i < agents:
                worst["reward"] = max(worst["reward"], abs(float(out.reward[i]) - rewards_hw[i]))
                left = not bool(now.present[i])
                assert left == (v.crashed or hw.has_arrived(v)), (k, i)
        if now.present[:agents].all():
            worst["obs"] = max(worst["obs"], float(np.abs(out.obs[:agents] - observations(obs_hw)).max()))
        if terminated or truncated or not now.present[:agents].any():
            break
    return worst


# (the decision rate and the dtype each once: the suite is compile-bound, and the two together cover both)
@pytest.mark.parametrize(("policy_frequency", "x64"), [(5, True), (1, False)], ids=["5-float64", "1-float32"])
def test_the_four_agent_world_follows_highway_env(policy_frequency, x64):
    with jax.enable_x64(x64):
        env = Intersection(policy_frequency=policy_frequency)
        hw = highway(policy_frequency)
        for seed in (0,) if x64 else (0, 1):  # float64: one episode per policy (the suite is compile- and time-bound)
            for name, policy in POLICIES.items():
                if name == "stops" and not x64:
                    continue
                worst = compare(env, hw, seed, policy)
                for key, tol in TOL[x64].items():
                    assert worst[key] <= tol, (seed, name, key, worst)


def test_a_reset_starts_like_highway_envs():
    hw = highway(1)
    hw.reset(seed=0)
    env = Intersection()
    ours = env.init_state(jax.random.PRNGKey(0))
    for i, v in enumerate(hw.controlled_vehicles):  # the same lanes, headings, speeds, targets and routes
        assert lane_id(v.lane_index) == int(ours.route[i, 0]) and int(ours.seg[i]) == 0
        assert [lane_id(x) for x in v.route[:3]] == ROUTE_BY_GOAL[i % 4, 1].tolist()
        assert float(ours.heading[i]) == pytest.approx(v.heading, abs=1e-6)
        assert (float(ours.speed[i]), float(ours.target_speed[i])) == (v.speed, v.target_speed)
        # the start along the lane: 60 + 5 N(1, 1) m, so |s - 65| is a few times 5 m in both
        s_hw = v.lane.local_coordinates(v.position)[0]
        s_ours = float(np.linalg.norm(np.asarray(ours.pos[i]) - [(2, 111), (-111, 2), (-2, -111), (111, -2)][i]))
        assert abs(s_hw - 65) < 25 and abs(s_ours - 65) < 25
    assert len(hw.road.vehicles) == 4  # highway-env's challenger started within 20 m of an agent and was removed


@pytest.mark.parametrize("policy_frequency", [1])
def test_traffic_follows_highway_env(policy_frequency):
    with jax.enable_x64(True):
        env = Intersection(n_agents=1, n_max=1, initial_vehicle_count=10, max_others=12,
                           policy_frequency=policy_frequency)
        hw = highway(policy_frequency, agents=1, initial=10)
        for seed in (1, 4):
            worst = compare(env, hw, seed, lambda k: [1])
            assert worst["pos"] <= 1e-9 and worst["speed"] <= 1e-9 and worst["reward"] <= 1e-6, (seed, worst)
