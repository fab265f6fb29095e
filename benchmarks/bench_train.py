"""``make bench-train``: training throughput of our value learners, and our QMIX against JaxMARL's.

All in one run on this machine, with two host devices (one per CPU core):

a. every value learner (dqn, vdn, qmix, manager, and qmix with a GRU agent) on
   Cooperative Pursuit with 20 wolves (``envs_jax.make("pursuit", n_wolves=20)``), 256
   parallel envs per seed, rollouts of 4 steps, the CNN torso, learning from the first
   update; one seed per host device (seeds sharded over a ``"seed"`` mesh as
   :mod:`jaxmarl_lab.runner` does). Each learner runs in its own child process so its
   peak RSS is its own. Reported: agent-steps/s including learning (env-steps x active
   wolves / s, summed over the seeds), updates/s (of each seed; the seeds run side by
   side), compile time (``jax.jit(...).lower(...).compile()``), XLA's memory analysis
   of the compiled chunk (arguments + temporaries) and the process's peak RSS
   (``ru_maxrss``; ``jax.devices()[0].memory_stats()`` is None on CPU);
b. JaxMARL's own ``baselines/QLearning/qmix_rnn.py`` (from a checkout given with
   ``--jaxmarl-repo``) with its ``ql_rnn_mpe`` config on ``MPE_simple_spread_v3``, run as
   a subprocess (a small runner written to a temporary folder composes the config with
   hydra exactly as ``qmix_rnn.py +alg=ql_rnn_mpe alg.TOTAL_TIMESTEPS=N`` would, then
   calls the script's ``make_train`` and times compile and run apart), against our QMIX
   (``recurrent="gru"``) with the same hyperparameters mapped onto :class:`ValueConfig`,
   on :class:`envs_jax.adapters.JaxMARLEnv`. The same metric for both: the team return
   (sum over the agents of their episode returns, which is what JaxMARL's
   ``MPELogWrapper`` reports) of the training episodes of the last 5% of updates, and of
   512 greedy episodes at the end. Things JaxMARL's config uses that our config space
   lacks are listed in the results. JaxMARL's in-training evaluation is off
   (``alg.TEST_DURING_TRAINING=False``: ours has none in its timed run). ``--seeds`` (default 2):
   JaxMARL vmaps them on one device; ours runs twice, sharding them over the host devices and
   with all of them on one device (``ours_one_device``, its ratios ``same_devices``: the like for
   like headline); with more than one seed the runner gives JaxMARL's orthogonal init a
   LAPACK-free QR (:func:`jaxmarl_lab.networks.init.lapack_free_qr`: a batched LAPACK QR
   deadlocks XLA:CPU here);
c. JaxMARL's ``qmix_rnn.py`` again, unmodified, on our pursuit (4 wolves, 20 x 20, 26-step
   episodes) through :mod:`envs_jax.adapters.as_jaxmarl` (the runner points the script's ``make``
   at the bridge), beside our QMIX-GRU with the same mapped hyperparameters on the same world.

Results go to ``benchmarks/results/train.json`` (written atomically, with the load average
before and after each part-b and part-c run). ``--skip-a`` / ``--skip-b`` / ``--skip-c`` leave a
part out and keep its last results (``kept_from_previous_run``: the machine state they were measured in).
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402

import envs_jax  # noqa: E402
from benchmarks import common  # noqa: E402
from jaxmarl_lab.config import learner_config  # noqa: E402
from jaxmarl_lab.learners.value import ValueConfig, make_train  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "train.json"
LEARNERS: dict[str, dict[str, Any]] = {
    "dqn": {"algo": "dqn"},
    "vdn": {"algo": "vdn"},
    "qmix": {"algo": "qmix"},
    "manager": {"algo": "manager"},
    "qmix-gru": {"algo": "qmix", "recurrent": "gru"},
}

# ------------------------------------------------------------------------------------------ part a: pursuit


def time_learner(name: str, num_envs: int = 256, rollout_len: int = 4, chunk: int = 3, repeats: int = 2,
                 seeds: int | None = None) -> dict:
    """Throughput of one learner on pursuit with 20 wolves; ``repeats`` timed chunks of ``chunk`` updates."""
    seeds = jax.device_count() if seeds is None else seeds
    env = envs_jax.make("pursuit", n_wolves=20)
    extra = dict(LEARNERS[name])
    algo = extra.pop("algo")
    cfg = learner_config("pursuit", algo, dict(num_envs=num_envs, rollout_len=rollout_len, torso="cnn",
                                               total_steps=num_envs * rollout_len * chunk * (repeats + 1),
                                               learning_starts=0, **extra))
    figures, metrics = common.time_trainer(make_train(cfg, env), seeds, chunk, repeats)
    loss = np.asarray(metrics["loss"])
    if not np.isfinite(loss).all() or not (loss > 0).all():
        raise RuntimeError(f"{name}: the timed updates did not all learn (loss {loss})")
    del figures["sharded"]  # train.json's rows have never carried it
    return {"learner": name, "config": cfg.to_dict(), **figures}


def time_learner_in_child(name: str, **kw: Any) -> dict:
    """:func:`time_learner` in a fresh process (its own peak RSS, no compilations of the others)."""
    return common.run_child("benchmarks.bench_train", name, kw)


# ------------------------------------------------------------------------------------------ part b: vs JaxMARL

# Written to a temporary folder and run with this interpreter; imports JaxMARL's script, copies none of it.
_JAXMARL_RUNNER = r'''
"""Run JaxMARL's baselines/QLearning/qmix_rnn.py make_train, compile and run timed apart."""
import copy, json, os, sys, time, types

repo, out_path, overrides = sys.argv[1], sys.argv[2], sys.argv[3:]
sys.path.insert(0, os.path.join(repo, "baselines", "QLearning"))
try:
    import wandb  # noqa: F401
except ImportError:  # WANDB_MODE=disabled: make_train never calls wandb
    sys.modules["wandb"] = types.ModuleType("wandb")

import jax
import numpy as np
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import qmix_rnn

world = json.loads(os.environ.get("ENVS_JAX_WORLD", "null"))
if world is not None:  # part c: the script's own make() builds our world through the JaxMARL bridge
    from envs_jax.adapters.as_jaxmarl import multi_agent_env

    qmix_rnn.make = lambda name, **kw: multi_agent_env(world["name"], **{**world["kwargs"], **kw})

with initialize_config_dir(config_dir=os.path.join(repo, "baselines", "QLearning", "config"), version_base=None):
    cfg = compose(config_name="config", overrides=overrides)
config = OmegaConf.to_container(cfg)
config = {**config, **config["alg"]}  # as qmix_rnn.single_run merges it
env, env_name = qmix_rnn.env_from_config(copy.deepcopy(config))
if config["NUM_SEEDS"] > 1:
    # vmapped over seeds, flax's orthogonal init is a batched LAPACK QR, which deadlocks XLA:CPU here (see
    # jaxmarl_lab/networks/init.py); the script's init gets the same Q (diag(R) > 0) from Gram-Schmidt instead
    from jaxmarl_lab.networks.init import lapack_free_qr

    lapack_free_qr()
rngs = jax.random.split(jax.random.PRNGKey(config["SEED"]), config["NUM_SEEDS"])
t0 = time.perf_counter()
train = jax.jit(jax.vmap(qmix_rnn.make_train(config, env))).lower(rngs).compile()
compile_s = time.perf_counter() - t0
c0, t0 = time.process_time(), time.perf_counter()
outs = jax.block_until_ready(train(rngs))
run_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
train_state, buffer_state, test_state, _ = outs["runner_state"]
# every buffer item is one env's NUM_STEPS-step rollout begun by batch_reset: one whole 26-step MPE episode;
# rewards["__all__"] is the sum of the agents' rewards, so its sum over the rollout is the team return
rew = np.asarray(jax.device_get(buffer_state.experience.rewards["__all__"]))  # [seeds, envs, slots, 1, steps]
idx = np.asarray(jax.device_get(buffer_state.current_index)).reshape(-1)
n_updates = int(config["NUM_UPDATES"])
last = max(1, int(round(float(os.environ.get("BENCH_LAST", "0.05")) * n_updates)))
slots = rew.shape[2]
train_ret = []
for s, i in enumerate(idx):
    take = [(int(i) - 1 - k) % slots for k in range(min(last, n_updates, slots))]
    train_ret.append(float(rew[s][:, take].sum(-1).mean()))
greedy = None
if test_state is not None:
    greedy = np.asarray(jax.device_get(test_state["returned_episode_returns"]))
    # MPELogWrapper reports the agents' summed return, LogWrapper (our worlds) each agent's: times the agents
    greedy = (greedy.reshape(-1) * (1 if world is None else env.num_agents)).tolist()
res = {"config": {k: v for k, v in config.items() if k != "alg"}, "compile_s": compile_s, "run_s": run_s,
       "cpu_s": cpu_s, "num_updates": n_updates, "steps_per_update": config["NUM_STEPS"] * config["NUM_ENVS"],
       "num_seeds": int(config["NUM_SEEDS"]), "last_updates": last, "final_train_return": train_ret,
       "final_greedy_return": greedy, "jax": jax.__version__}
with open(out_path, "w") as f:
    json.dump(res, f)
'''


def jaxmarl_alg_config(repo: Path) -> dict:
    """JaxMARL's ``ql_rnn_mpe`` config, read from the checkout (hydra/omegaconf semantics)."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(repo / "baselines" / "QLearning" / "config" / "alg" /
                                                 "ql_rnn_mpe.yaml"))


def mapped_config(jm: dict, total: int) -> tuple[ValueConfig, list[str]]:
    """Our QMIX-GRU config with JaxMARL's hyperparameters, and what could not be mapped (or differs)."""
    steps = int(jm["NUM_STEPS"])
    cfg = ValueConfig(
        algo="qmix", recurrent="gru", torso="mlp", agent_id=True, double_q=True,
        num_envs=int(jm["NUM_ENVS"]), rollout_len=steps, total_steps=total,
        buffer_size=int(jm["BUFFER_SIZE"]) * steps,  # JaxMARL's BUFFER_SIZE counts rollouts of NUM_STEPS steps
        batch_size=int(jm["BUFFER_BATCH_SIZE"]),  # rollouts (sequences) per batch in both
        grad_steps=int(jm["NUM_EPOCHS"]), learning_starts=int(jm["LEARNING_STARTS"]),
        gamma=float(jm["GAMMA"]), lr=float(jm["LR"]), optimizer="radam",
        anneal_lr=bool(jm.get("LR_LINEAR_DECAY", False)), max_grad_norm=float(jm["MAX_GRAD_NORM"]),
        eps_start=float(jm["EPS_START"]), eps_end=float(jm["EPS_FINISH"]),
        eps_steps=max(1, int(float(jm["EPS_DECAY"]) * total)), eps_schedule="linear",
        target_update=float(jm["TARGET_UPDATE_INTERVAL"]) if float(jm["TAU"]) == 1.0 else float(jm["TAU"]),
        hidden=int(jm["HIDDEN_SIZE"]), mixer_embed=int(jm["MIXER_EMBEDDING_DIM"]),
        hyper_embed=int(jm["MIXER_HYPERNET_HIDDEN_DIM"]),
        mixer_init_scale=float(jm["MIXER_INIT_SCALE"]) if jm.get("MIXER_INIT_SCALE") else None,
        # JaxMARL's RNNQNetwork: the one-hot id appended to the obs, one orthogonal(1.0) dense layer, the GRU
        # (flax's initialisers), an orthogonal(1.0) Q head
        mlp_layers=1, agent_id_at="obs", agent_init="orthogonal",
        # JaxMARL bootstraps each step from the next step of the same rollout; on MPE every stored sequence is one
        # whole 26-step episode (rollout_len = episode length, from a reset), so "shifted" gives the same loss as
        # "exact" with one GRU step per stored step instead of two
        seq_targets="shifted",
    )
    gaps = [
        "time limit: JaxMARL drops the last step of every 26-step episode from its loss (rewards[:-1] against "
        "Q_tot[1:]); ours keeps it and bootstraps it from its final observation (truncated)",
        f"LR_LINEAR_DECAY: JaxMARL's schedule counts gradient steps (from LEARNING_STARTS) to 1e-10; anneal_lr "
        f"counts updates to 0 (lr {100 * int(jm['LEARNING_STARTS']) / max(total, 1):.0f}% of LR lower throughout)",
        "TEST_DURING_TRAINING=False: JaxMARL's in-training evaluation (512 greedy episodes every 5% of updates) "
        "is off, so it reports no greedy return; ours evaluates once after training, untimed",
        "equivalent on MPE, not a gap: JaxMARL resets every env at the start of each update, ours keeps the envs "
        "running (auto-reset), which with rollout_len = episode length also starts every rollout at a reset; "
        "JaxMARL averages the loss over all steps, ours over active agents (all active in MPE)",
    ]
    if jm.get("REW_SCALE", 1) != 1:
        gaps.append(f"REW_SCALE={jm['REW_SCALE']} has no counterpart")
    return cfg, gaps


def run_jaxmarl(repo: Path, total: int, seeds: int, world: dict | None = None) -> dict:
    """JaxMARL's qmix_rnn.py with ql_rnn_mpe and TOTAL_TIMESTEPS=total, as a subprocess; its timings and returns.
    With ``world`` (``{"name", "kwargs"}``), on that world of ours through :mod:`envs_jax.adapters.as_jaxmarl`."""
    env_name = common.MPE if world is None else f"envs_jax_{world['name']}"
    # its in-training evaluation off (ours has none inside the timed run)
    overrides = ["+alg=ql_rnn_mpe", f"alg.TOTAL_TIMESTEPS={total}", f"alg.ENV_NAME={env_name}", "WANDB_MODE=disabled",
                 f"NUM_SEEDS={seeds}", "SEED=0", "alg.TEST_DURING_TRAINING=False"]
    os.environ["ENVS_JAX_WORLD"] = json.dumps(world)
    try:
        return common.run_jaxmarl_script(_JAXMARL_RUNNER, "qmix_rnn.py", repo, [], overrides, common.LAST)
    finally:
        del os.environ["ENVS_JAX_WORLD"]


def run_ours(cfg: ValueConfig, seeds: int, devices: int | None = None) -> dict:
    """Our QMIX-GRU on JaxMARLEnv(MPE): the whole run of every seed in one jitted call, compile timed apart (the seeds
    over ``devices`` host devices, default all)."""
    r = common.run_on_mpe(make_train, cfg, seeds, 1, "QMIX", devices)
    del r["runs"]  # one run: train.json has never carried the list
    return r


# ------------------------------------------------------------------------------------------ part c: JaxMARL on ours

# four wolves on a 20 x 20 map, every slot active, 26-step episodes (JaxMARL's ql_rnn_mpe rollout: one episode)
# minimap=0: no global state, as when the JSON's figures were measured (the bridge gives JaxMARL's script no state)
PURSUIT_VS = {"map_size": 20, "n_wolves": 4, "n_max": 4, "max_steps": 26, "minimap": 0}


def part_c(con: Console, repo: Path | None, total: int, seeds: int) -> dict:
    """JaxMARL's qmix_rnn.py on our pursuit through the JaxMARL bridge beside our QMIX-GRU on the same world."""
    skipped = common.jaxmarl_missing(con)
    if skipped is not None:
        return skipped
    repo = common.usable_repo(con, repo, "QLearning/qmix_rnn.py", "ql_rnn_mpe")
    alg = jaxmarl_alg_config(repo) if repo is not None else None
    if alg is None:
        return {"skipped": "part c needs --jaxmarl-repo: it runs JaxMARL's script"}
    cfg, gaps = mapped_config(alg, total)
    world = {"name": "pursuit", "kwargs": PURSUIT_VS}
    out: dict[str, Any] = {
        "env": f"envs_jax pursuit {PURSUIT_VS}", "total_timesteps": total, "seeds": seeds,
        "jaxmarl_version": common.jaxmarl_version(), "jaxmarl_repo": str(repo), "jaxmarl_alg_config": alg,
        "not_mapped": [
            "the mixer's state: JaxMARL's CTRolloutManager concatenates the agents' observations; pursuit with "
            "minimap=0 has no global state, so our QMIX mixes on the masked mean of the agents' observations",
            "early ends: an episode that ends before 26 steps (every sheep caught) is reset inside JaxMARL's rollout, "
            "so its rollout return can span two episodes; ours counts episodes", *gaps],
        "metric": "team return (sum over the 4 wolves of their episode returns): training episodes of the last "
                  f"{common.LAST:.0%} of updates, and {common.GREEDY_EPISODES} greedy episodes at the end"}
    common.compare(con, out, (f"qmix_rnn.py on multi_agent_env('pursuit'), {total:,} env-steps, {seeds} seed(s)",
                              lambda: with_load(lambda: run_jaxmarl(repo, total, seeds, world))),
                   ("QMIX-GRU on the same pursuit", lambda: with_load(lambda: common.run_learner(
                       make_train, cfg, envs_jax.make("pursuit", **PURSUIT_VS), seeds, 1, "QMIX"))))
    return out


def with_load(run: Any) -> dict:
    """``run()`` with the load average before and after it."""
    load0 = os.getloadavg()
    r = run()
    r["load_average_before"], r["load_average_after"] = load0, os.getloadavg()
    return r


# ------------------------------------------------------------------------------------------ main


def _write(results: dict) -> None:
    common.write_json(RESULTS, results)


def part_b(con: Console, repo: Path | None, total: int, seeds: int) -> dict:
    """Ours vs JaxMARL's qmix_rnn.py on MPE simple spread; a dict with a 'skipped' reason where it cannot run."""
    skipped = common.jaxmarl_missing(con)
    if skipped is not None:
        return skipped
    repo = common.usable_repo(con, repo, "QLearning/qmix_rnn.py", "ql_rnn_mpe")
    jm = None if repo is None else jaxmarl_alg_config(repo)
    alg = jm or dict(NUM_ENVS=8, NUM_STEPS=26, BUFFER_SIZE=5000, BUFFER_BATCH_SIZE=32, HIDDEN_SIZE=64,
                     MIXER_EMBEDDING_DIM=32, MIXER_HYPERNET_HIDDEN_DIM=128, MIXER_INIT_SCALE=0.001, EPS_START=1.0,
                     EPS_FINISH=0.05, EPS_DECAY=0.1, MAX_GRAD_NORM=25, TARGET_UPDATE_INTERVAL=200, TAU=1.0,
                     NUM_EPOCHS=1, LR=0.005, LEARNING_STARTS=10000, LR_LINEAR_DECAY=True, GAMMA=0.9)
    cfg, gaps = mapped_config(alg, total)
    out: dict[str, Any] = {**common.part_b_out(repo, total, seeds), "jaxmarl_alg_config": alg, "not_mapped": gaps,
                           "metric": "team return (sum over agents of episode returns = JaxMARL MPELogWrapper's "
                                     f"returned_episode_returns): training episodes of the last {common.LAST:.0%} of "
                                     f"updates, and {common.GREEDY_EPISODES} greedy episodes at the end"}
    theirs = None if repo is None else (f"qmix_rnn.py, ql_rnn_mpe, TOTAL_TIMESTEPS={total:,}, {seeds} seed(s)",
                                        lambda: with_load(lambda: run_jaxmarl(repo, total, seeds)))
    common.compare(con, out, theirs,
                   (f"QMIX-GRU on JaxMARLEnv({common.MPE})", lambda: with_load(lambda: run_ours(cfg, seeds))),
                   lambda: with_load(lambda: run_ours(cfg, seeds, devices=1)))
    return out


def main(argv: list[str] | None = None) -> dict:
    """Run parts a and b, print the tables and ratios, write the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", default=",".join(LEARNERS), help="comma-separated part-a learners")
    p.add_argument("--chunk", type=int, default=None, help="part a: updates per compiled chunk (default 3, quick 2)")
    p.add_argument("--repeats", type=int, default=None, help="part a: timed chunks (default 2, quick 1)")
    p.add_argument("--total-timesteps", type=int, default=None,
                   help="part b: env-steps of each run (default 1,000,000, quick 208,000)")
    p.add_argument("--skip-c", action="store_true", help="no part c (JaxMARL's script on our pursuit)")
    common.add_part_args(p)
    args = p.parse_args(argv)
    args.skip_more = {"jaxmarl_on_pursuit": args.skip_c}
    return common.bench_main(args, time_learner, "bench-train", common.memory_note("learner", "chunk"), RESULTS, _parts)


def _parts(con: Console, results: dict, args: Any) -> None:
    """Parts a and b into ``results``, their tables printed."""
    chunk = args.chunk or (2 if args.quick else 3)
    repeats = args.repeats or (1 if args.quick else 2)
    total = args.total_timesteps or (208_000 if args.quick else 1_000_000)
    learners = [] if args.skip_a else [n for n in args.learners.split(",") if n]
    rows = common.time_all(con, learners, LEARNERS, "learner",
                           lambda name: time_learner_in_child(name, chunk=chunk, repeats=repeats), 2)
    if not args.skip_a:
        results["pursuit"] = rows
    if rows:
        _write(results)
        con.print(common.pursuit_table(f"training on pursuit, 20 wolves, {rows[0]['config']['num_envs']} envs x "
                                       f"{rows[0]['seeds']} seeds (one per device), rollout "
                                       f"{rows[0]['config']['rollout_len']}, CNN torso", rows, 2))

    if not args.skip_b:
        b = results["vs_jaxmarl"] = part_b(con, args.jaxmarl_repo, total, args.seeds)
        if "ours" in b:
            common.print_vs(con, b, "QMIX-GRU", total, args.seeds, "ValueConfig", greedy_diff=False)
    if not args.skip_c:
        c = results["jaxmarl_on_pursuit"] = part_c(con, args.jaxmarl_repo, total, args.seeds)
        if "ours" in c:
            con.print(common.vs_table(f"QMIX-GRU on our pursuit {PURSUIT_VS}, JaxMARL's script through the bridge, "
                                      f"{total:,} env-steps x {args.seeds} seed(s)", c, greedy_diff=False))


if __name__ == "__main__":
    main()
