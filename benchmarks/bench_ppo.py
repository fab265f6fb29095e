"""``make bench-train``, second part: IPPO throughput on pursuit, and our IPPO against JaxMARL's.

All in one run on this machine, with two host devices (one per CPU core):

a. IPPO (:mod:`jaxmarl_lab.learners.ppo`, ``algo="ippo"``) on Cooperative Pursuit with 20
   wolves (``envs_jax.make("pursuit", n_wolves=20)``), 256 parallel envs per seed, the
   pursuit preset's PPO settings (4 epochs x 4 minibatches, lr 5e-4, agent ids) with
   rollouts of ``--rollout`` (8) steps and the preset's MLP torso (``--torsos mlp,cnn,cnn-s2`` adds
   the default CNN torso that :mod:`benchmarks.bench_train` gives the value learners, two 3x3
   convs at full resolution (its speed and memory: the README's Speed section), and ``cnn-s2``,
   the CNN with a stride-2 first conv, ``torso="cnn:16x3s2,32x3"``, a quarter of the
   convolutions' work); one seed per host device, sharded over a ``"seed"`` mesh
   as :mod:`jaxmarl_lab.runner` does. Each torso runs in its own child process so its peak
   RSS is its own. Reported as :func:`benchmarks.bench_train.time_learner` reports the value
   learners: agent-steps/s including learning (env-steps x active wolves / s, summed over
   the seeds), updates/s (of each seed), compile time, XLA's memory analysis of the compiled
   chunk and the child's peak RSS (``ru_maxrss``). Then MA-POCA (:mod:`jaxmarl_lab.learners.poca`)
   on the swarm's 3 v 3 tank fight against random tanks, the swarm preset with 256 envs x 64 steps
   (``--skip-poca`` leaves it out), measured the same way (no peer: JaxMARL has no MA-POCA);
b. JaxMARL's own ``baselines/IPPO/ippo_ff_mpe.py`` (from a checkout given with
   ``--jaxmarl-repo``) with its ``ippo_ff_mpe.yaml`` config on ``MPE_simple_spread_v3``, run
   as a subprocess (a small runner written to a temporary folder composes the config with
   hydra as ``ippo_ff_mpe.py TOTAL_TIMESTEPS=N NUM_SEEDS=S`` would, calls the script's
   ``make_train``, times compile and run apart), against our IPPO with the same
   hyperparameters mapped onto :class:`PPOConfig`, on :class:`envs_jax.adapters.JaxMARLEnv`,
   ``--seeds`` (2) seeds each: JaxMARL vmaps them on one device as its ``main`` does; ours runs
   them sharded over the host devices and again on one device (``ours_one_device``, ratios
   ``same_devices``: the like for like headline). Each compiled training runs ``--runs`` (2) times with
   the same keys and the fastest is reported (the machine is shared: noise only adds). The
   same metric for both: the team return (sum over the agents of their episode returns,
   which is what JaxMARL's ``MPELogWrapper`` reports per agent) averaged over the training
   episodes that end in the last 5% of updates, and over 512 greedy episodes at the end.
   The runner reads JaxMARL's completed episodes exactly by giving the script a subclass of
   its ``MPELogWrapper`` that also reports ``return x episode-ended`` (a logging change
   only); JaxMARL's own per-step ``returned_episode_returns`` is kept in the results too.
   What the mapping cannot carry over is listed in the results. ``--profile STEPS`` splits
   each side's update into rollout + GAE and epochs the same way for both (1-seed runs with
   1 and 4 epochs: the slope is one epoch).

Results go to ``benchmarks/results/ppo.json`` (written atomically; ``train.json`` belongs to
:mod:`benchmarks.bench_train`).
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402

import envs_jax  # noqa: E402
from benchmarks import common  # noqa: E402
from jaxmarl_lab.config import learner_config  # noqa: E402
from jaxmarl_lab.learners.ppo import PPOConfig, make_train  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "ppo.json"
# part a's rows: a name -> the IPPO torso it times
TORSOS = {"mlp": "mlp", "cnn": "cnn", "cnn-s2": "cnn:16x3s2,32x3"}

# ------------------------------------------------------------------------------------------ part a: pursuit


def time_ippo(name: str = "mlp", num_envs: int = 256, rollout_len: int = 8, chunk: int = 1, repeats: int = 2,
              seeds: int | None = None) -> dict:
    """IPPO's throughput on pursuit with 20 wolves and the torso ``TORSOS[name]``; ``repeats`` timed chunks of
    ``chunk`` updates (after one untimed chunk)."""
    torso = TORSOS[name]
    seeds = jax.device_count() if seeds is None else seeds
    env = envs_jax.make("pursuit", n_wolves=20)
    cfg = learner_config("pursuit", "ippo", dict(num_envs=num_envs, rollout_len=rollout_len, torso=torso,
                                                 total_steps=num_envs * rollout_len * chunk * (repeats + 1)))
    figures, metrics = common.time_trainer(make_train(cfg, env), seeds, chunk, repeats)
    for k in ("loss", "entropy"):
        if not np.isfinite(np.asarray(metrics[k])).all():
            raise FloatingPointError(f"ippo/{name}: non-finite {k} in the timed updates")
    return {"learner": f"ippo-{name}", "config": cfg.to_dict(), **figures,
            "grad_steps_per_update": cfg.epochs * cfg.minibatches}


def time_poca(num_envs: int = 256, rollout_len: int = 64, chunk: int = 1, repeats: int = 2,
              seeds: int | None = None) -> dict:
    """MA-POCA's throughput on the swarm (3 v 3 tanks against random ones, the group reward apart), the swarm
    preset's settings with ``num_envs`` envs; timed as :func:`time_ippo`."""
    from jaxmarl_lab.learners import poca

    seeds = jax.device_count() if seeds is None else seeds
    env = envs_jax.make("swarm", group_in_reward=False)
    cfg = learner_config("swarm", "poca", dict(num_envs=num_envs, rollout_len=rollout_len,
                                               total_steps=num_envs * rollout_len * chunk * (repeats + 1)))
    figures, metrics = common.time_trainer(poca.make_train(cfg, env), seeds, chunk, repeats)
    for k in ("loss", "baseline_loss", "entropy"):
        if not np.isfinite(np.asarray(metrics[k])).all():
            raise FloatingPointError(f"{POCA}: non-finite {k} in the timed updates")
    return {"learner": POCA, "config": cfg.to_dict(), **figures, "grad_steps_per_update": cfg.epochs * cfg.minibatches}


POCA = "poca-swarm"  # the MA-POCA row of part a


def time_part_a(name: str, **kw: Any) -> dict:
    """A row of part a: IPPO with the torso ``name``, or MA-POCA on the swarm (:data:`POCA`)."""
    return time_poca(**kw) if name == POCA else time_ippo(name, **kw)


def time_ippo_in_child(torso: str, **kw: Any) -> dict:
    """:func:`time_part_a` in a fresh process (its own peak RSS, no compilations of the others)."""
    return common.run_child("benchmarks.bench_ppo", torso, kw)


# ------------------------------------------------------------------------------------------ part b: vs JaxMARL

# Written to a temporary folder and run with this interpreter; imports JaxMARL's script, copies none of it.
_JAXMARL_RUNNER = r'''
"""Run JaxMARL's baselines/IPPO/ippo_ff_mpe.py make_train, compile and run timed apart, then greedy episodes."""
import json, os, sys, time, types

repo, out_path, greedy_episodes, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
overrides = sys.argv[5:]
sys.path.insert(0, os.path.join(repo, "baselines", "IPPO"))
try:
    import wandb  # noqa: F401
except ImportError:  # the script logs every update through io_callback -> wandb.log
    sys.modules["wandb"] = types.SimpleNamespace(log=lambda *a, **k: None)
else:
    wandb.init(mode="disabled")

import jax
import jax.numpy as jnp
import numpy as np
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import jaxmarl
import ippo_ff_mpe


class CountingLogWrapper(ippo_ff_mpe.LogWrapper):
    """JaxMARL's MPELogWrapper, whose info also carries return x episode-ended (logging only)."""

    def step(self, key, state, action):
        obs, state, reward, done, info = super().step(key, state, action)
        info["bench_ended_return"] = info["returned_episode_returns"] * info["returned_episode"]
        return obs, state, reward, done, info


ippo_ff_mpe.LogWrapper = CountingLogWrapper
with initialize_config_dir(config_dir=os.path.join(repo, "baselines", "IPPO", "config"), version_base=None):
    cfg = compose(config_name="ippo_ff_mpe", overrides=overrides)
config = OmegaConf.to_container(cfg)
if config["NUM_SEEDS"] > 1:  # its orthogonal init vmapped is a batched LAPACK QR: see jaxmarl_lab/networks/init.py
    from jaxmarl_lab.networks.init import lapack_free_qr

    lapack_free_qr()
rngs = jax.random.split(jax.random.PRNGKey(config["SEED"]), config["NUM_SEEDS"])
t0 = time.perf_counter()
train = jax.jit(jax.vmap(ippo_ff_mpe.make_train(config))).lower(rngs).compile()  # as main(): vmap(jit(make_train))
compile_s = time.perf_counter() - t0
times = []  # (wall, cpu) of each repeat of the whole run, same keys (the same result each time)
for _ in range(repeats):
    c0, t0 = time.process_time(), time.perf_counter()
    out = jax.block_until_ready(train(rngs))
    times.append((time.perf_counter() - t0, time.process_time() - c0))
run_s, cpu_s = min(times)
m = {k: np.asarray(v) for k, v in out["metrics"].items()}  # [seeds, updates], means over steps x actors
n_updates = int(config["NUM_UPDATES"])
last = max(1, int(round(float(os.environ.get("BENCH_LAST", "0.05")) * n_updates)))
# per update: mean(return x ended) / mean(ended) = the mean team return of the episodes ended in it
ended = m["returned_episode"][:, -last:].sum(1)
train_ret = (m["bench_ended_return"][:, -last:].sum(1) / np.maximum(ended, 1e-12)).tolist()
carried = m["returned_episode_returns"][:, -last:].mean(1).tolist()

# greedy episodes with the trained actor (argmax of its logits), on the unwrapped env
env = jaxmarl.make(config["ENV_NAME"], **config["ENV_KWARGS"])
net = ippo_ff_mpe.ActorCritic(env.action_space(env.agents[0]).n, activation=config["ACTIVATION"])
params = out["runner_state"][0].params


def greedy(p, key):
    obs, st = jax.vmap(env.reset)(jax.random.split(key, greedy_episodes))

    def step(c, k):
        obs, st, ret, live = c
        x = jnp.stack([obs[a] for a in env.agents], 1)  # [E, n, obs]
        pi, _ = net.apply(p, x)
        act = jnp.argmax(pi.logits, -1)
        obs, st, rew, dones, _ = jax.vmap(env.step)(jax.random.split(k, greedy_episodes), st,
                                                    {a: act[:, i] for i, a in enumerate(env.agents)})
        ret = ret + live * sum(rew[a] for a in env.agents)
        return (obs, st, ret, live * (1.0 - dones["__all__"])), None

    z = jnp.zeros(greedy_episodes)
    (_, _, ret, live), _ = jax.lax.scan(step, (obs, st, z, z + 1.0), jax.random.split(key, env.max_steps + 1))
    return ret, live


g_ret, g_live = jax.jit(jax.vmap(greedy))(params, jax.random.split(jax.random.PRNGKey(1), config["NUM_SEEDS"]))
if float(np.asarray(g_live).max()) > 0:
    raise RuntimeError("a greedy episode did not end within max_steps + 1 steps")
res = {"config": config, "compile_s": compile_s, "run_s": run_s, "cpu_s": cpu_s, "runs": times,
       "num_updates": n_updates,
       "steps_per_update": config["NUM_STEPS"] * config["NUM_ENVS"], "num_seeds": int(config["NUM_SEEDS"]),
       "last_updates": last, "final_train_return": train_ret, "final_returned_episode_returns": carried,
       "final_greedy_return": np.asarray(g_ret).mean(-1).tolist(), "jax": jax.__version__}
with open(out_path, "w") as f:
    json.dump(res, f)
'''


def jaxmarl_ippo_config(repo: Path) -> dict:
    """JaxMARL's ``ippo_ff_mpe.yaml``, read from the checkout (hydra/omegaconf semantics)."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(repo / "baselines" / "IPPO" / "config" / "ippo_ff_mpe.yaml"))


# ippo_ff_mpe.yaml as published (used for our side when no checkout is given)
PUBLISHED = {"LR": 2.5e-4, "NUM_ENVS": 16, "NUM_STEPS": 128, "TOTAL_TIMESTEPS": 1e7, "UPDATE_EPOCHS": 4,
             "NUM_MINIBATCHES": 4, "GAMMA": 0.99, "GAE_LAMBDA": 0.95, "CLIP_EPS": 0.2, "ENT_COEF": 0.01,
             "VF_COEF": 0.5, "MAX_GRAD_NORM": 0.5, "ACTIVATION": "tanh", "ENV_NAME": common.MPE, "ENV_KWARGS": {},
             "ANNEAL_LR": True, "SEED": 30, "NUM_SEEDS": 10}


def mapped_config(jm: dict, total: int) -> tuple[PPOConfig, list[str]]:
    """Our IPPO config with JaxMARL's ``ippo_ff_mpe`` hyperparameters, and what could not be mapped."""
    cfg = PPOConfig(
        algo="ippo", num_envs=int(jm["NUM_ENVS"]), rollout_len=int(jm["NUM_STEPS"]), total_steps=total,
        epochs=int(jm["UPDATE_EPOCHS"]), minibatches=int(jm["NUM_MINIBATCHES"]), gamma=float(jm["GAMMA"]),
        gae_lambda=float(jm["GAE_LAMBDA"]), clip=float(jm["CLIP_EPS"]), vf_coef=float(jm["VF_COEF"]),
        ent_coef=float(jm["ENT_COEF"]), lr=float(jm["LR"]), anneal_lr=bool(jm["ANNEAL_LR"]),
        max_grad_norm=float(jm["MAX_GRAD_NORM"]),
        clip_value=True,  # JaxMARL clips the value loss with CLIP_EPS, as ours does with clip
        hidden=64, torso="mlp",  # JaxMARL: separate actor and critic MLPs of 2 x 64 units
        agent_id=False,  # JaxMARL's IPPO feeds the observation alone
        reward_alpha=1.0, norm_obs=False, norm_value=False, recurrent="none",
    )
    gaps = [
        f"ACTIVATION={jm['ACTIVATION']}: JaxMARL's hidden layers use it; our MLP torso is ReLU (not configurable)",
        "init: JaxMARL's hidden layers are orthogonal(sqrt 2); ours are flax's default (lecun normal); both heads "
        "are orthogonal(0.01) (policy) and orthogonal(1) (value) in both",
        "time limit: JaxMARL's GAE treats the MPE time limit as terminal (no bootstrap) and bootstraps the rollout's "
        "end from the reset observation of an env that just ended; ours bootstraps every truncation from its true "
        "last observation",
        "minibatches: JaxMARL shuffles (step, env, agent) samples; ours shuffles (step, env) samples with the agents "
        "of one env together (the same 1536 agent-samples per minibatch)",
        "host round trips: JaxMARL's script sends every update's metrics to the host (jax.experimental.io_callback "
        "to wandb.log, a no-op here) inside its timed run; ours returns its metrics with the run's result",
        f"SEED={jm['SEED']}, NUM_SEEDS={jm['NUM_SEEDS']}, TOTAL_TIMESTEPS={jm['TOTAL_TIMESTEPS']:g}: the budget and "
        "seed count are the benchmark's (--total-timesteps, --seeds) for both; JaxMARL vmaps its seeds on one "
        "device, ours shards them over the host devices (ours_one_device: on one device too)",
    ]
    if jm.get("ENV_KWARGS"):
        gaps.append(f"ENV_KWARGS={jm['ENV_KWARGS']} are not passed to our JaxMARLEnv")
    return cfg, gaps


def run_jaxmarl(repo: Path, total: int, seeds: int, extra: tuple[str, ...] = (), repeats: int = 1) -> dict:
    """JaxMARL's ippo_ff_mpe.py with TOTAL_TIMESTEPS=total, NUM_SEEDS=seeds (and ``extra`` hydra overrides) as a
    subprocess: compile time, the fastest of ``repeats`` runs of the compiled training (wall, and its CPU time),
    returns."""
    overrides = [f"TOTAL_TIMESTEPS={total}", f"NUM_SEEDS={seeds}", f"ENV_NAME={common.MPE}", "WANDB_MODE=disabled",
                 *extra]
    return common.run_jaxmarl_script(_JAXMARL_RUNNER, "ippo_ff_mpe.py", repo,
                                     [str(common.GREEDY_EPISODES), str(repeats)], overrides, common.LAST)


def run_ours(cfg: PPOConfig, seeds: int, repeats: int = 1, devices: int | None = None) -> dict:
    """Our IPPO on JaxMARLEnv(MPE): the whole run of every seed in one jitted call, compile timed apart; the
    fastest of ``repeats`` runs (same keys, the same result each time); the seeds over ``devices`` host devices
    (default all)."""
    return common.run_on_mpe(make_train, cfg, seeds, repeats, "IPPO", devices)


def profile_epochs(con: Console, repo: Path | None, cfg: PPOConfig, total: int, epochs: tuple[int, int] = (1, 4),
                   repeats: int = 2) -> dict:
    """Where an update's time goes, measured the same way for both sides without touching either's code: one
    seed runs ``total`` env-steps with ``UPDATE_EPOCHS`` / ``epochs`` of ``epochs[0]`` and of ``epochs[1]``; the
    slope is the cost of one epoch (``minibatches`` gradient steps and the shuffle), the rest (rollout, GAE and
    the update's other work) is the intercept. CPU and wall milliseconds per update."""
    out: dict[str, Any] = {"method": "1-seed runs with epochs[0] and epochs[1] epochs per update: ms_per_epoch "
                                     "= the slope, ms_rollout_gae_rest = the intercept", "epochs": epochs,
                           "total_timesteps": total, "seeds": 1}
    sides = {"ours": lambda e: run_ours(PPOConfig(**{**cfg.to_dict(), "epochs": e, "total_steps": total}), 1,
                                        repeats)}
    if repo is not None:
        sides["jaxmarl"] = lambda e: run_jaxmarl(repo, total, 1, (f"UPDATE_EPOCHS={e}",), repeats)
    for name, run in sides.items():
        runs = {e: run(e) for e in epochs}
        res: dict[str, Any] = {}
        for clock in ("cpu_s", "run_s"):
            ms = {e: 1e3 * r[clock] / r["num_updates"] for e, r in runs.items()}
            per_epoch = (ms[epochs[1]] - ms[epochs[0]]) / (epochs[1] - epochs[0])
            rest = ms[epochs[0]] - epochs[0] * per_epoch
            tag = "cpu" if clock == "cpu_s" else "wall"
            res[f"{tag}_ms_per_update"] = {str(e): v for e, v in ms.items()}
            res[f"{tag}_ms_per_epoch"] = per_epoch
            res[f"{tag}_ms_rollout_gae_rest"] = rest
        learn = cfg.epochs * res["cpu_ms_per_epoch"]
        res["learning_share_at_config_epochs"] = learn / (learn + res["cpu_ms_rollout_gae_rest"])
        out[name] = res
        con.print(f"    profile {name}: rollout+GAE+rest {res['cpu_ms_rollout_gae_rest']:.1f} CPU-ms/update, "
                  f"{res['cpu_ms_per_epoch']:.1f} CPU-ms per epoch ({cfg.minibatches} minibatches)")
    return out


def part_b(con: Console, repo: Path | None, total: int, seeds: int, profile: int = 0, repeats: int = 2) -> dict:
    """Ours vs JaxMARL's ippo_ff_mpe.py on MPE simple spread; a dict with a 'skipped' reason where it cannot run."""
    skipped = common.jaxmarl_missing(con)
    if skipped is not None:
        return skipped
    repo = common.usable_repo(con, repo, "IPPO/ippo_ff_mpe.py", "ippo_ff_mpe.yaml")
    if repo is not None and importlib.util.find_spec("distrax") is None:
        con.print("[yellow]part b: ippo_ff_mpe.py imports distrax, which is not installed (pip install -e "
                  "\".[bench]\"): JaxMARL's script is skipped[/]")
        repo = None
    jm = PUBLISHED if repo is None else jaxmarl_ippo_config(repo)
    cfg, gaps = mapped_config(jm, total)
    out: dict[str, Any] = {**common.part_b_out(repo, total, seeds), "jaxmarl_config": jm, "not_mapped": gaps,
                           "metric": "team return (sum over agents of episode returns = the agent mean of JaxMARL "
                                     "MPELogWrapper's returned_episode_returns): mean over the training episodes "
                                     f"that end in the last {common.LAST:.0%} of updates, and over "
                                     f"{common.GREEDY_EPISODES} greedy (argmax) episodes at the end"}
    theirs = None if repo is None else (f"ippo_ff_mpe.py, TOTAL_TIMESTEPS={total:,}, {seeds} seed(s)",
                                        lambda: run_jaxmarl(repo, total, seeds, repeats=repeats))
    common.compare(con, out, theirs, (f"IPPO on JaxMARLEnv({common.MPE})", lambda: run_ours(cfg, seeds, repeats)),
                   lambda: run_ours(cfg, seeds, repeats, devices=1))
    if "jaxmarl" in out:
        out["return_diff"] = out["ours"]["train_return"] - out["jaxmarl"]["train_return"]
    if profile:
        con.print(f"  profile: 1 seed, {profile:,} env-steps, 1 and 4 epochs, each side ...")
        out["profile"] = profile_epochs(con, repo, cfg, profile, repeats=repeats)
    return out


# ------------------------------------------------------------------------------------------ main


def _write(results: dict) -> None:
    common.write_json(RESULTS, results)


def main(argv: list[str] | None = None) -> dict:
    """Run parts a and b, print the tables and ratios, write the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--torsos", default="mlp", help="comma-separated part-a torsos (mlp, cnn, cnn-s2; cnn is the "
                                                    "slowest and needs the most memory, README: Speed)")
    p.add_argument("--rollout", type=int, default=8, help="part a: rollout length per update (default 8)")
    p.add_argument("--repeats", type=int, default=None, help="part a: timed updates (default 2, quick 1)")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="part b: env-steps of each seed (default 2,000,000, quick 409,600)")
    p.add_argument("--runs", type=int, default=None, help="part b: timed runs of each compiled training, the "
                                                           "fastest reported (default 2, quick 1)")
    p.add_argument("--profile", type=int, default=0, metavar="STEPS",
                   help="part b: also split each side's update time into rollout+GAE and epochs, from 1-seed runs "
                        "of STEPS env-steps with 1 and 4 epochs (e.g. 409600; default off)")
    p.add_argument("--skip-poca", action="store_true", help="part a without MA-POCA on the swarm")
    common.add_part_args(p)
    args, _ = p.parse_known_args(argv)  # make bench-train passes bench_train's BENCH_ARGS to both modules
    # a part not run this time keeps its last results (--torsos "" --skip-b: MA-POCA alone)
    args.skip_more = {"pursuit": args.skip_a or not args.torsos.strip(","), "swarm": args.skip_a or args.skip_poca}
    note = common.memory_note("torso", "timed chunk")
    return common.bench_main(args, time_part_a, "bench-train (PPO)", note, RESULTS, _parts)


def _parts(con: Console, results: dict, args: Any) -> None:
    """Parts a and b into ``results``, their tables printed."""
    repeats = args.repeats or (1 if args.quick else 2)
    total = args.total_timesteps or (409_600 if args.quick else 2_000_000)
    torsos = [] if args.skip_a else [t for t in args.torsos.split(",") if t]
    rows = common.time_all(con, torsos, TORSOS, "torso", lambda torso: {
        **time_ippo_in_child(torso, rollout_len=args.rollout, repeats=repeats), "load_average": os.getloadavg()},
        3, prefix="ippo-")
    if rows:
        results["pursuit"] = rows
        _write(results)
        c = rows[0]["config"]
        con.print(common.pursuit_table(
            f"IPPO on pursuit, 20 wolves, {c['num_envs']} envs x {rows[0]['seeds']} seeds (one per device), rollout "
            f"{c['rollout_len']}, {c['epochs']} epochs x {c['minibatches']} minibatches", rows, 3))

    if not args.skip_a and not args.skip_poca:
        swarm = results["swarm"] = common.time_all(con, [POCA], (POCA,), "learner", lambda name: {
            **time_ippo_in_child(name, repeats=repeats), "load_average": os.getloadavg()}, 3, world="swarm")
        _write(results)
        c = swarm[0]["config"]
        con.print(common.pursuit_table(
            f"MA-POCA on the swarm, 3 v 3 tanks, {c['num_envs']} envs x {swarm[0]['seeds']} seeds (one per device), "
            f"rollout {c['rollout_len']}, {c['epochs']} epochs x {c['minibatches']} minibatches", swarm, 3))

    if not args.skip_b:
        runs = args.runs or (1 if args.quick else 2)
        b = results["vs_jaxmarl"] = part_b(con, args.jaxmarl_repo, total, args.seeds, args.profile, runs)
        b["load_average_end"] = os.getloadavg()
        if "ours" in b:
            common.print_vs(con, b, "IPPO", total, args.seeds, "PPOConfig", greedy_diff=True)


if __name__ == "__main__":
    main()
