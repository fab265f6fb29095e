"""Throughput of the peer simulators our pure-JAX worlds are compared against.

Both peers are driven with uniform random actions on the CPU of this machine, with
observations materialised every step. Each benchmark returns a dict with the keys
``env_steps_per_s``, ``agent_steps_per_s``, ``seconds`` (wall time measured),
``env_steps``, ``agent_steps`` and ``cpu_over_wall`` (process CPU time over wall time:
about 1.0 means single-threaded, more means the engine used several cores).

Run from the repository root::

    python -m benchmarks.peers --seconds 5 --which all
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

__all__ = ["highway_intersection", "magent2_engine", "magent2_pursuit", "magent2_tiger", "main",
           "pettingzoo_sisl_pursuit"]

# Constant-density MAgent2 configurations (map size, predators, prey): 40 agents per 10^4 cells.
MAGENT2_SCALING: tuple[tuple[int, int, int], ...] = (
    (100, 20, 20),
    (316, 200, 200),
    (1000, 2000, 2000),
)


def _result(
    env_steps: int, agent_steps: int, wall: float, cpu: float
) -> dict[str, float]:
    """Pack raw counters into the common result dict."""
    wall = max(wall, 1e-12)
    return {
        "env_steps_per_s": env_steps / wall,
        "agent_steps_per_s": agent_steps / wall,
        "seconds": wall,
        "env_steps": env_steps,
        "agent_steps": agent_steps,
        "cpu_over_wall": cpu / wall,
    }


def magent2_engine(
    config: Any,
    counts: tuple[int, ...],
    map_size: int = 100,
    walls_frac: float = 0.01,
    max_steps: int = 300,
    seconds: float = 10.0,
    seed: int = 0,
) -> dict:
    """Time MAgent2's raw C++ GridWorld engine on ``config`` with random actions.

    ``config`` is a builtin config's name (``"pursuit"``, ``"double_attack"``, ...; built
    with ``map_size``) or a ``magent2.gridworld.Config``; ``counts`` is the number of
    agents of each group, in the engine's group order (``env.get_handles()``).

    Each step fetches every group's observations, sets uniform random int32 actions for
    every live agent, steps the engine, fetches rewards and clears the dead. The world is
    reset (random walls covering ``walls_frac`` of the cells, then every group's agents
    at random) when the engine reports done, after a step that began with a populated
    group emptied (as our worlds end when a team is gone) or after ``max_steps`` steps;
    resets are inside the timed loop. Agent-steps count the live agents that acted,
    summed over every group.
    """
    try:
        import magent2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the MAgent2 peers need the 'magent2' package (pip install magent2)"
        ) from exc

    rng = np.random.default_rng(seed)
    env = magent2.GridWorld(config, map_size=map_size)
    env.set_seed(seed)
    handles = env.get_handles()
    if len(handles) != len(counts):
        raise RuntimeError(f"expected {len(counts)} groups in MAgent2 {config}, got {len(handles)}")
    n_actions = [int(env.get_action_space(h)[0]) for h in handles]
    n_walls = int(map_size * map_size * walls_frac)

    def reset() -> None:
        env.reset()
        if n_walls > 0:
            env.add_walls(method="random", n=n_walls)
        for handle, count in zip(handles, counts, strict=True):
            if count > 0:
                env.add_agents(handle, method="random", n=count)

    reset()
    env_steps = agent_steps = frame = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    while time.perf_counter() - t0 < seconds:
        for handle in handles:
            env.get_observation(handle)
        gone = False
        for handle, n_act, count in zip(handles, n_actions, counts, strict=True):
            n = env.get_num(handle)
            gone |= count > 0 and n == 0
            agent_steps += n
            env.set_action(handle, rng.integers(n_act, size=n, dtype=np.int32))
        done = env.step()
        for handle in handles:
            env.get_reward(handle)
        env.clear_dead()
        env_steps += 1
        frame += 1
        if done or gone or frame >= max_steps:
            reset()
            frame = 0
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return _result(env_steps, agent_steps, wall, cpu)


def magent2_pursuit(
    map_size: int = 100,
    n_predators: int = 20,
    n_prey: int = 20,
    walls_frac: float = 0.01,
    max_steps: int = 300,
    seconds: float = 10.0,
    seed: int = 0,
) -> dict:
    """MAgent2's engine on its builtin ``pursuit`` config (:func:`magent2_engine`)."""
    return magent2_engine("pursuit", (n_predators, n_prey), map_size=map_size, walls_frac=walls_frac,
                          max_steps=max_steps, seconds=seconds, seed=seed)


def magent2_tiger(map_size: int = 50, n_tigers: int = 20, n_deer: int = 20, walls_frac: float = 0.04,
                  max_steps: int = 200, tiger_step_recover: float = 0.0, seconds: float = 10.0, seed: int = 0) -> dict:
    """MAgent2's engine on its tiger-deer game (:func:`magent2_engine`).

    MAgent2 has no builtin config named ``tiger_deer``: the game's config is the one its
    ``tiger_deer_v4`` environment builds (``magent2.environments.tiger_deer.get_config``;
    the same bodies as the builtin ``double_attack``: deer view 1, tigers view 4 and
    attack range 1, pair-attack reward). ``tiger_step_recover`` defaults to 0 as our
    Cooperative Tiger (no starvation; MAgent's default -0.1 starves random tigers). The
    groups are deer then tigers, 4% random walls as ``tiger_deer_v4``; the episode length
    is ours (200).
    """
    try:
        from magent2.environments.tiger_deer.tiger_deer import get_config
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("magent2_tiger needs the 'magent2' package (pip install magent2)") from exc
    config = get_config(map_size, False, seed, tiger_step_recover=tiger_step_recover, deer_attacked=-0.1)
    return magent2_engine(config, (n_deer, n_tigers), map_size=map_size, walls_frac=walls_frac,
                          max_steps=max_steps, seconds=seconds, seed=seed)


def pettingzoo_sisl_pursuit(
    n_evaders: int = 20,
    n_pursuers: int = 20,
    max_cycles: int = 500,
    seconds: float = 10.0,
    seed: int = 0,
) -> dict:
    """Time PettingZoo SISL ``pursuit_v6.parallel_env`` (or v5; pure numpy/Python engine).

    Configuration choice: 20 pursuers vs 20 evaders on the default 16x16 map (other
    arguments at their defaults: obs_range 7, n_catch 2, the central rectangular
    building of 63 cells, leaving 193 free cells). SISL pursuit has no hard limit on
    ``n_evaders``/``n_pursuers``; spawning only requires that agents of one group are not
    on the same or adjacent cells (rejection sampling), which 20 per group on 193 free
    cells satisfies easily, so the exact 20 vs 20 count is used. The map is much denser
    than MAgent2's 100x100 (about 16% vs 0.4% of cells occupied). Only pursuers are
    agents (evaders move by the built-in random controller), so agent-steps count the
    pursuers that acted. Actions are sampled from each agent's seeded ``action_space``;
    the observation dict returned by ``step`` (every agent's 7x7x3 view) counts as
    materialised. The env resets when every agent is terminated or truncated (at the
    latest after ``max_cycles`` cycles); resets are inside the timed loop.
    """
    pursuit = _sisl_pursuit()
    env = pursuit.parallel_env(
        n_evaders=n_evaders, n_pursuers=n_pursuers, max_cycles=max_cycles
    )
    env.reset(seed=seed)
    spaces = {agent: env.action_space(agent) for agent in env.possible_agents}
    for i, agent in enumerate(env.possible_agents):
        spaces[agent].seed(seed + i)

    env_steps = agent_steps = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    while time.perf_counter() - t0 < seconds:
        actions = {agent: spaces[agent].sample() for agent in env.agents}
        _obs, _rew, terms, truncs, _infos = env.step(actions)
        env_steps += 1
        agent_steps += len(actions)
        if not env.agents or all(terms[a] or truncs[a] for a in terms):
            env.reset()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    env.close()
    return {**_result(env_steps, agent_steps, wall, cpu), "version": pursuit.__name__.rsplit(".", 1)[1]}


def highway_intersection(
    agents: int = 4,
    initial_vehicle_count: int = 10,
    spawn_probability: float = 0.6,
    policy_frequency: int = 1,
    seconds: float = 10.0,
    seed: int = 0,
) -> dict:
    """Time highway-env's multi-agent intersection (``intersection-multi-agent-v0``; numpy/Python).

    ``agents`` controlled vehicles with intersection-v0's observation (kinematics of the
    nearest 15 vehicles) and discrete speed actions each, IDM traffic from
    ``initial_vehicle_count`` vehicles and ``spawn_probability``, decisions at
    ``policy_frequency`` Hz over 15 Hz simulation, 13 s episodes: the settings our
    ``intersection`` world is benchmarked at. Random actions; every controlled vehicle
    counts as acting every step (highway-env keeps crashed and arrived ones on the road);
    resets inside the timed loop.
    """
    import warnings

    from highway_env.envs.intersection_env import MultiAgentIntersectionEnv

    obs = {"type": "Kinematics", "vehicles_count": 15, "features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"],
           "features_range": {"x": [-100, 100], "y": [-100, 100], "vx": [-20, 20], "vy": [-20, 20]},
           "absolute": True, "flatten": False, "observe_intentions": False}
    act = {"type": "DiscreteMetaAction", "longitudinal": True, "lateral": False, "target_speeds": [0, 4.5, 9]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = MultiAgentIntersectionEnv(config={
            "observation": {"type": "MultiAgentObservation", "observation_config": obs},
            "action": {"type": "MultiAgentAction", "action_config": act}, "controlled_vehicles": agents,
            "initial_vehicle_count": initial_vehicle_count, "spawn_probability": spawn_probability,
            "policy_frequency": policy_frequency})
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        env_steps = agent_steps = 0
        t0 = time.perf_counter()
        c0 = time.process_time()
        while time.perf_counter() - t0 < seconds:
            _obs, _rew, term, trunc, _info = env.step(tuple(int(a) for a in rng.integers(0, 3, agents)))
            env_steps += 1
            agent_steps += agents
            if term or trunc:
                env.reset()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    env.close()
    import highway_env

    return {**_result(env_steps, agent_steps, wall, cpu), "version": highway_env.__version__}


def _sisl_pursuit() -> Any:
    """PettingZoo's newest SISL pursuit module: ``pursuit_v6`` (1.28+; v5's rules with an optional
    ``center_box_size`` left at its default) or ``pursuit_v5``."""
    import importlib
    import warnings

    for version in ("pursuit_v6", "pursuit_v5"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                return importlib.import_module(f"pettingzoo.sisl.{version}")
        except ImportError:
            continue
        except Exception as exc:  # PettingZoo raises DeprecatedEnv for a retired version
            if type(exc).__name__ != "DeprecatedEnv":
                raise
    raise ImportError("pettingzoo_sisl_pursuit needs 'pettingzoo[sisl]' (pip install 'pettingzoo[sisl]')")


def _print_table(rows: list[dict[str, Any]]) -> None:
    """Print one line per benchmark run."""
    header = (
        f"{'benchmark':<36} {'env-steps/s':>12} {'agent-steps/s':>14} {'cpu/wall':>9}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        print(
            f"{row['name']:<36} {row['env_steps_per_s']:>12,.0f} "
            f"{row['agent_steps_per_s']:>14,.0f} {row['cpu_over_wall']:>9.2f}"
        )


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: run the chosen peers, print a table and a JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=10.0, help="timed seconds per run"
    )
    parser.add_argument(
        "--which", choices=("magent2", "pettingzoo", "all"), default="all"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="also run MAgent2 at constant density: map 316 200v200 and map 1000 2000v2000",
    )
    args = parser.parse_args(argv)

    rows: list[dict[str, Any]] = []
    if args.which in ("magent2", "all"):
        configs = MAGENT2_SCALING if args.scaling else MAGENT2_SCALING[:1]
        for map_size, n_pred, n_prey in configs:
            res = magent2_pursuit(
                map_size=map_size,
                n_predators=n_pred,
                n_prey=n_prey,
                seconds=args.seconds,
                seed=args.seed,
            )
            name = f"magent2 pursuit map{map_size} {n_pred}v{n_prey}"
            rows.append({"name": name, **res})
        res = magent2_tiger(seconds=args.seconds, seed=args.seed)
        rows.append({"name": "magent2 tiger_deer map50 20v20", **res})
    if args.which in ("pettingzoo", "all"):
        res = pettingzoo_sisl_pursuit(seconds=args.seconds, seed=args.seed)
        rows.append({"name": f"pettingzoo sisl {res['version']} 16x16 20v20", **res})

    _print_table(rows)
    print(json.dumps({"peers": rows}))


if __name__ == "__main__":
    main()
