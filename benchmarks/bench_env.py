"""``make bench-env``: our worlds against MAgent2's C++ engine (and pursuit against PettingZoo SISL).

All in one run on this machine:

* ours: Cooperative Pursuit at the paper's scale (map 100, 20 wolves and 20 sheep,
  1% walls), auto-reset, the wolves' observations consumed by a linear Q policy
  acting epsilon-greedily (so they are really materialised), random sheep; batches of
  parallel envs sharded over the host devices (2 here, one per CPU core);
* MAgent2's raw engine on the same settings with random actions (observations of
  both groups fetched every step);
* PettingZoo SISL ``pursuit_v6`` (``pursuit_v5`` before PettingZoo 1.28; numpy), random actions.

Then Cooperative Tiger (map 50, 20 tigers + 20 deer, 4% walls) the same way against MAgent2's
tiger-deer game at the same settings (``peers.magent2_tiger``), Cooperative Queue (map 30,
3-5 agents on 5 slots), which has no MAgent2 game to compare with (no ratio), the swarm's 3 v 3 tank fight
(random opponents, a linear policy on the float views, at 1024+ envs; no peer: the paper's Unity scene is not
public), and the
intersection (4 controlled vehicles in IDM traffic, 1 Hz decisions, a linear policy on the
float views) against highway-env's multi-agent intersection at the same settings with random
actions (``peers.highway_intersection``; ``--intersection-only`` runs just this part, ``--worlds swarm`` just
that world of the per-world part).

Agent-steps count every body that acts (both teams), as MAgent2's figure does.
Also measured: cost per agent-step at 40, 400 and 4000 agents at constant density,
and our figure with the sheep observing too (scripted "flee" sheep read their views).
Results go to ``benchmarks/results/env.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

import envs_jax  # noqa: E402
from benchmarks import peers  # noqa: E402
from benchmarks.common import keep_skipped, write_json  # noqa: E402
from envs_jax.core import Discrete  # noqa: E402
from envs_jax.wrappers import AutoReset  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "env.json"
SCALES = ((100, 20), (316, 200), (1000, 2000))  # (map, wolves = sheep): 40 bodies per 10^4 cells


def _linear_policy(env, key):
    """A linear Q-function over the flattened uint8 view, acting epsilon-greedily (eps 0.1).

    int8 weights on the view's bytes read as int8 (255 reads as -1), an int8 dot with
    int32 sums: the quantised layout a CPU inference policy uses (half the cost of bf16 here).
    """
    if isinstance(env.action_spec, dict):
        return _linear_mixed_policy(env, key)
    floating = jnp.issubdtype(env.obs_dtype, jnp.floating)  # float views (the intersection): a float32 dot
    shape = (int(np.prod(env.obs_shape)), env.num_actions)
    w = jax.random.normal(key, shape) if floating else jax.random.randint(key, shape, -127, 128).astype(jnp.int8)

    def act(key, ts):
        x = ts.obs.reshape(ts.obs.shape[0], -1)
        if floating:
            q = jnp.where(ts.action_mask, jnp.dot(x, w), -jnp.inf)
        else:
            q = jnp.where(ts.action_mask, jnp.dot(jax.lax.bitcast_convert_type(x, jnp.int8), w,
                                                  preferred_element_type=jnp.int32), jnp.iinfo(jnp.int32).min)
        bits = jax.random.bits(key, (2, q.shape[0]))  # one draw for both (randint and uniform cost more)
        explore = bits[0] < np.uint32(0.1 * 2**32)
        rand = (bits[1] % env.num_actions).astype(jnp.int32)  # modulo bias ~3e-9
        return jnp.where(explore, rand, jnp.argmax(q, -1))

    return act


def _linear_mixed_policy(env, key):
    """A linear policy over the float views for a mixed action spec (the swarm's tanks): per Box leaf ``tanh`` of a
    linear map, per Discrete leaf the argmax of masked linear logits."""
    leaves, tree = jax.tree.flatten(env.action_spec)
    sizes = [leaf.n if isinstance(leaf, Discrete) else int(np.prod(leaf.shape)) for leaf in leaves]
    w = jax.random.normal(key, (int(np.prod(env.obs_shape)), sum(sizes))) * 0.1

    def act(key, ts):
        out = jnp.split(jnp.dot(ts.obs.reshape(ts.obs.shape[0], -1), w), np.cumsum(sizes)[:-1], -1)
        return jax.tree.unflatten(tree, [
            jnp.argmax(jnp.where(ts.action_mask, o, -jnp.inf), -1).astype(jnp.int32) if isinstance(leaf, Discrete)
            else jnp.tanh(o).reshape(o.shape[0], *leaf.shape) for leaf, o in zip(leaves, out, strict=True)])

    return act


def _random_policy(env, key):
    def act(key, ts):
        return jax.random.randint(key, (env.n_max,), 0, env.num_actions)
    return act


WORLDS = {  # world -> its make() overrides at the benchmark's settings (n sets the team sizes, see _world)
    "pursuit": {"map_size": 100, "n": 20},  # 20 wolves + 20 sheep, 1% walls
    "tiger": {"map_size": 50, "n": 20},  # 20 tigers + 20 deer, 4% walls (the world's default)
    "queue": {"map_size": 30, "n": 5},  # 3-5 agents (the world's default) on 5 slots
    "swarm": {"map_size": None, "n": 3},  # 3 v 3 tanks, 200 m x 160 m, against random tanks
}
# the intersection at highway-env's intersection settings: 4 controlled vehicles, 10 initial IDM vehicles, spawns
INTERSECTION = {"n_agents": 4, "n_max": 4, "initial_vehicle_count": 10, "spawn_probability": 0.6,
                "policy_frequency": 1}


def _world(world: str, map_size: int | None, n: int | None, opponent: str) -> envs_jax.Env:
    """``world`` at the benchmark's settings: ``n`` slots per team, two-team worlds filled with ``n`` per team."""
    if world == "intersection":  # no grid: its own settings
        return envs_jax.make(world, **INTERSECTION)
    if world == "swarm":  # no grid: its default arena and teams
        return envs_jax.make(world, opponent=opponent)
    map_size = WORLDS[world]["map_size"] if map_size is None else map_size
    n = WORLDS[world]["n"] if n is None else n
    if world == "queue":  # one group, its drawn count kept; no opponent
        return envs_jax.make("queue", map_size=map_size, n_max=n)
    first = {"pursuit": "n_wolves", "tiger": "n_tigers"}[world]
    return envs_jax.make(world, map_size=map_size, n_max=n, opponent=opponent, **{first: n})


def _acting(state, ts) -> jax.Array:
    """Bodies of every team that act on a step from ``state`` (a two-team match or a one-group grid world; in other
    worlds the active agents of the time step ``ts``)."""
    world = getattr(state, "world", state)
    if hasattr(world, "bodies"):
        return world.bodies.alive.sum()
    return world.alive.sum() if hasattr(world, "alive") else ts.active.sum()  # the swarm's tanks of both teams


def time_ours(batch: int, map_size: int | None = None, n: int | None = None, opponent: str = "random",
              steps: int = 100, repeats: int = 3, policy: str = "linear", auto_reset: bool = True,
              observe: bool = True, world: str = "pursuit", min_seconds: float = 0.0) -> dict:
    """Agent-steps/s of ``world`` (``WORLDS``) with a linear policy, ``batch`` envs over every host device.

    ``map_size`` and ``n`` (slots per team) default to the world's benchmark settings. Agent-steps
    count every body that acts (both teams), summed over the timed steps. The timed loop runs
    ``repeats`` rollouts of ``steps`` steps, more until it has run ``min_seconds``.
    ``policy="random"``, ``auto_reset=False`` and ``observe=False`` switch parts off for the profile.
    """
    env = base = _world(world, map_size, n, opponent)
    if auto_reset:
        env = AutoReset(env)
    act = (_linear_policy if policy == "linear" else _random_policy)(env, jax.random.key(42))
    mesh = jax.make_mesh((jax.device_count(),), ("env",))
    spec = PartitionSpec("env")

    def rollout(key, state, ts):
        def body(carry, k):
            state, ts = carry
            k_act, k_env = jax.random.split(k)
            acting = _acting(state, ts)
            state, new = env.step(k_env, state, act(k_act, ts))
            ts = new if observe else new.replace(obs=ts.obs)  # observe=False lets XLA drop the views
            return (state, ts), (ts.reward.sum(), acting)
        (state, ts), (rew, acting) = jax.lax.scan(body, (state, ts), jax.random.split(key, steps))
        return state, ts, (rew.sum(), acting.sum())

    def sharded(f):
        return jax.jit(jax.shard_map(jax.vmap(f), mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))

    run, reset = sharded(rollout), sharded(env.reset)
    keys = [jax.device_put(jax.random.split(jax.random.key(i), batch), NamedSharding(mesh, spec))
            for i in range(repeats + 1)]
    t0 = time.perf_counter()
    state, ts = reset(keys[0])
    state, ts, r = run(keys[0], state, ts)
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    acted = []
    while len(acted) < repeats or time.perf_counter() - t0 < min_seconds:
        state, ts, (_, acting) = run(keys[1 + len(acted) % repeats], state, ts)
        acted.append(acting)
        if min_seconds:
            jax.block_until_ready(acting)
    jax.block_until_ready(acted)
    wall = time.perf_counter() - t0
    env_steps = len(acted) * steps * batch
    agent_steps = float(sum(np.asarray(a, np.float64).sum() for a in acted))
    grid = getattr(base, "grid", None)
    return {"world": world, "batch": batch, "map": getattr(base.cfg, "map_size", None),
            "agents": base.n_max if grid is None else grid.n,
            "opponent": None if world in ("queue", "intersection") else opponent,
            "env_steps_per_s": env_steps / wall, "agent_steps_per_s": agent_steps / wall,
            "us_per_agent_step": wall / agent_steps * 1e6, "acting_per_env_step": agent_steps / env_steps,
            "compile_plus_first_s": compile_s, "seconds": wall}


SETTINGS = {"pursuit": "map 100, 20v20, 1% walls", "tiger": "map 50, 20v20, 4% walls", "queue": "map 30, 3-5 of 5",
            "swarm": "3v3 tanks, 200 x 160 m"}
NO_PEER = {  # the worlds without a peer to compare with, and why
    "queue": "MAgent2 has no queue game (its builtin configs: battle, double_attack, forest, pursuit), so the queue "
             "has no MAgent2 figure and no ratio",
    "swarm": "the swarm paper's Unity scene is not public and MAgent2 has no tank game: no peer, no ratio"}


def _sweep(con: Console, batches: list[int], world: str, steps: int = 100) -> tuple[list[dict], dict]:
    """``time_ours`` on ``world`` at every batch size (rollouts of ``steps``, at least 1 s timed each), printed; the
    runs and the fastest."""
    runs = []
    for b in batches:
        r = time_ours(b, world=world, min_seconds=1.0, steps=steps)
        runs.append(r)
        con.print(f"  ours {world} batch {b:5d}: {r['agent_steps_per_s']:,.0f} agent-steps/s "
                  f"({r['env_steps_per_s']:,.0f} env-steps/s; compile+first {r['compile_plus_first_s']:.1f}s)")
    return runs, max(runs, key=lambda r: r["agent_steps_per_s"])


def _intersection(con: Console, batches: list[int], seconds: float) -> dict:
    """Our intersection (``INTERSECTION``) at each batch size against highway-env at the same settings."""
    runs, top = _sweep(con, batches, "intersection", steps=13)  # one 13 s episode at 1 Hz per rollout
    hw = peers.highway_intersection(seconds=seconds, **{k: INTERSECTION[k] for k in (
        "initial_vehicle_count", "spawn_probability", "policy_frequency")}, agents=INTERSECTION["n_agents"])
    ratio = top["agent_steps_per_s"] / hw["agent_steps_per_s"]
    con.print(f"  highway-env {hw['version']} intersection: {hw['agent_steps_per_s']:,.1f} agent-steps/s; "
              f"ours / it: {ratio:,.0f}x (target 10,000x)")
    return {"settings": INTERSECTION, "ours": runs, "best": top, "highway_env": hw, "ratio_highway_env": ratio}


# the per-world part: each world against MAgent2's engine at the same settings where it has the game
WORLD_PEERS = {"tiger": peers.magent2_tiger, "queue": None, "swarm": None}


def _worlds(con: Console, names: list[str], batches: list[int], secs: float) -> dict:
    """``{world: {"ours", "best", "magent2", "ratio_magent2"}}`` for each of ``names`` (keys of WORLD_PEERS)."""
    worlds = {}
    for world in names:
        peer = WORLD_PEERS[world]
        # the swarm at 1024+ envs (its issue's setting): its batches are the others' times four
        runs, top = _sweep(con, [4 * b for b in batches] if world == "swarm" else batches, world)
        w = worlds[world] = {"ours": runs, "best": top, "magent2": None, "ratio_magent2": None}
        if peer is None:
            w["magent2_note"] = NO_PEER[world]
            con.print(f"  MAgent2 {world}: none ({NO_PEER[world]})")
            continue
        w["magent2"] = peer(seconds=secs)
        w["ratio_magent2"] = top["agent_steps_per_s"] / w["magent2"]["agent_steps_per_s"]
        con.print(f"  MAgent2 raw engine, {world}: {w['magent2']['agent_steps_per_s']:,.0f} agent-steps/s")
    return worlds


def _only_worlds(con: Console, names: list[str], batches: list[int], secs: float, machine: dict) -> dict:
    """``--worlds``: those worlds measured, every other result kept from the last run (and said so)."""
    previous = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    fresh = _worlds(con, names, batches, secs)
    results = {"machine": machine, "worlds": {**previous.get("worlds", {}), **fresh}}
    keep_skipped(results, RESULTS, {k: True for k in previous if k not in ("machine", "worlds",
                                                                           "kept_from_previous_run")})
    kept = previous.get("kept_from_previous_run", {})
    for world in set(results["worlds"]) - set(fresh):  # measured in an earlier run: where that run said
        results.setdefault("kept_from_previous_run", {})[f"worlds.{world}"] = (
            kept.get(f"worlds.{world}") or kept.get("worlds") or {"machine": previous.get("machine")})
    _write(results)
    con.print(f"wrote {RESULTS}")
    return results


def _write(results: dict) -> None:
    write_json(RESULTS, results)


def main(argv: list[str] | None = None) -> dict:
    """Run every measurement, print the table and ratios, write the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default=None, help="comma-separated env batch sizes to try (default 256,512,1024,2048;"
                   " --quick: 256)")
    p.add_argument("--seconds", type=float, default=10.0, help="wall time per peer measurement")
    p.add_argument("--quick", action="store_true", help="one batch size, short peer runs, no scaling or profile")
    p.add_argument("--intersection-batches", default="256,1024", help="batch sizes for the intersection")
    p.add_argument("--intersection-only", action="store_true",
                   help="only the intersection against highway-env; the other results are kept from the last run")
    p.add_argument("--worlds", default=None, metavar="NAMES",
                   help=f"only these of the per-world part ({','.join(WORLD_PEERS)}); the other results are kept "
                        f"from the last run")
    args = p.parse_args(argv)
    only = [w for w in (args.worlds or "").split(",") if w]
    if set(only) - set(WORLD_PEERS):
        p.error(f"--worlds: unknown {sorted(set(only) - set(WORLD_PEERS))}; choose from {', '.join(WORLD_PEERS)}")
    con = Console()
    batches = [int(b) for b in (args.batches or ("256" if args.quick else "256,512,1024,2048")).split(",")]
    secs = 2.0 if args.quick else args.seconds
    machine = {"processor": platform.processor(), "cores": os.cpu_count(), "jax": jax.__version__,
               "devices": [str(d) for d in jax.devices()]}

    con.print(f"[bold]bench-env[/] on {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"jax {jax.__version__}, devices {jax.devices()}")
    if only:
        return _only_worlds(con, only, batches, secs, machine)
    crossing = _intersection(con, [int(b) for b in args.intersection_batches.split(",")], secs)
    if args.intersection_only:
        results = {"machine": machine, "intersection": crossing}
        keep_skipped(results, RESULTS, {k: True for k in ("ours", "best", "ours_sheep_observing", "magent2",
                                                          "pettingzoo_sisl", "ratio_magent2", "ratio_pettingzoo",
                                                          "scaling", "profile", "worlds")})
        _write(results)
        con.print(f"wrote {RESULTS}")
        return results
    ours, best = _sweep(con, batches, "pursuit")
    flee = time_ours(best["batch"], opponent="flee")
    con.print(f"  ours, sheep observing too (flee): {flee['agent_steps_per_s']:,.0f} agent-steps/s")
    mag = peers.magent2_pursuit(seconds=secs)
    con.print(f"  MAgent2 raw engine: {mag['agent_steps_per_s']:,.0f} agent-steps/s")
    pz = peers.pettingzoo_sisl_pursuit(seconds=secs)
    con.print(f"  PettingZoo SISL {pz['version']}: {pz['agent_steps_per_s']:,.0f} agent-steps/s")
    worlds = _worlds(con, list(WORLD_PEERS), batches, secs)

    scaling = []
    if not args.quick:
        for (map_size, n), b in zip(SCALES, (best["batch"], max(best["batch"] // 20 * 2, 2), 2), strict=True):
            r = time_ours(b, map_size=map_size, n=n, steps=50 if n > 200 else 100)
            m = peers.magent2_pursuit(map_size=map_size, n_predators=n, n_prey=n, seconds=secs)
            r["magent2_us_per_agent_step"] = 1e6 / m["agent_steps_per_s"]
            scaling.append(r)

    profile = []
    if not args.quick:  # where the time goes: switch parts on one at a time
        for label, kw in (("engine step, random actions, no views", dict(policy="random", auto_reset=False,
                                                                           observe=False)),
                          ("+ wolves' views", dict(policy="random", auto_reset=False)),
                          ("+ linear policy on the views", dict(auto_reset=False)),
                          ("+ auto-reset (the full benchmark)", {})):
            r = time_ours(best["batch"], **kw)
            profile.append({"part": label, "us_per_env_step_per_core":
                            jax.device_count() * 1e6 / r["env_steps_per_s"], **r})

    t = Table(title="agent-steps/s, pursuit map 100, 20 wolves + 20 sheep")
    for col in ("simulator", "agent-steps/s", "env-steps/s", "ours / it"):
        t.add_column(col, justify="right")
    t.add_row(f"ours (batch {best['batch']}, linear policy)", f"{best['agent_steps_per_s']:,.0f}",
              f"{best['env_steps_per_s']:,.0f}", "1.0")
    t.add_row("ours, sheep observing (flee)", f"{flee['agent_steps_per_s']:,.0f}", f"{flee['env_steps_per_s']:,.0f}",
              f"{best['agent_steps_per_s'] / flee['agent_steps_per_s']:.2f}")
    t.add_row("MAgent2 raw C++ engine", f"{mag['agent_steps_per_s']:,.0f}", f"{mag['env_steps_per_s']:,.0f}",
              f"{best['agent_steps_per_s'] / mag['agent_steps_per_s']:.1f}x (target 10x)")
    t.add_row(f"PettingZoo SISL {pz['version']}", f"{pz['agent_steps_per_s']:,.0f}", f"{pz['env_steps_per_s']:,.0f}",
              f"{best['agent_steps_per_s'] / pz['agent_steps_per_s']:,.0f}x (target 1000x)")
    con.print(t)
    wt = Table(title="agent-steps/s, each world vs MAgent2's raw engine at its settings (target 10x)")
    for col in ("world", "settings", "batch", "ours", "MAgent2", "ours / MAgent2"):
        wt.add_column(col, justify="right")
    for world, top, m, ratio in (("pursuit", best, mag, best["agent_steps_per_s"] / mag["agent_steps_per_s"]),
                                 *((k, v["best"], v["magent2"], v["ratio_magent2"]) for k, v in worlds.items())):
        wt.add_row(world, SETTINGS[world], str(top["batch"]), f"{top['agent_steps_per_s']:,.0f}",
                   "no such game" if m is None else f"{m['agent_steps_per_s']:,.0f}",
                   "n/a" if ratio is None else f"{ratio:.1f}x")
    con.print(wt)
    if scaling:
        s = Table(title="cost per agent-step at constant density (us)")
        for col in ("agents", "map", "batch", "ours", "ours / ours@40", "MAgent2"):
            s.add_column(col, justify="right")
        for r in scaling:
            s.add_row(str(r["agents"]), str(r["map"]), str(r["batch"]), f"{r['us_per_agent_step']:.4f}",
                      f"{r['us_per_agent_step'] / scaling[0]['us_per_agent_step']:.2f}",
                      f"{r['magent2_us_per_agent_step']:.3f}")
        con.print(s)
    if profile:
        pt = Table(title=f"where the time goes (batch {best['batch']}, us per env-step per core)")
        for col in ("configuration", "us", "added"):
            pt.add_column(col, justify="right")
        prev = 0.0
        for r in profile:
            us = r["us_per_env_step_per_core"]
            pt.add_row(r["part"], f"{us:.2f}", f"{us - prev:+.2f}")
            prev = us
        con.print(pt)
    results = {
        "machine": machine, "intersection": crossing,
        "ours": ours, "best": best, "ours_sheep_observing": flee, "magent2": mag, "pettingzoo_sisl": pz,
        "ratio_magent2": best["agent_steps_per_s"] / mag["agent_steps_per_s"],
        "ratio_pettingzoo": best["agent_steps_per_s"] / pz["agent_steps_per_s"],
        "scaling": scaling, "profile": profile, "worlds": worlds,
    }
    _write(results)
    con.print(f"wrote {RESULTS}")
    return results


if __name__ == "__main__":
    main()
