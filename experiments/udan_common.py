"""What the GCTDE-UDAN paper's experiments share: its five algorithms, the smoke budgets, Fig. 5's
declaration (one training setting for every algorithm, the training curves as the figure, the greedy
policy's return as the table, the paper's words beside ours) and the physical experiments' (Tables V and
VI: baselines on 3 agents, GCTDE-UDAN on every count, all tested on every agent count x obstacle count
cell). Not an experiment itself (no ``EXPERIMENT``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from jaxmarl_lab.experiment import Algo, CellTable, Experiment, Profile, TableSpec, Test, count_settings

ALGOS = (Algo("dqn", "DQN", "tab:blue"), Algo("vdn", "VDN", "tab:orange"), Algo("qmix", "QMIX", "tab:green"),
         Algo("coma", "COMA", "tab:purple"), Algo("udan", "GCTDE-UDAN", "tab:red", emphasis=True))
NAMES = tuple(a.name for a in ALGOS)
VALUE = ("dqn", "vdn", "qmix")

VALUE_SMOKE = dict(total_steps=800, num_envs=4, rollout_len=25, target_update=2, learning_starts=100,
                   eps_steps=400, buffer_size=800, batch_size=16)
SMOKE_LEARNERS: dict[str, dict] = {
    **{a: VALUE_SMOKE for a in VALUE},
    "coma": dict(total_steps=200, num_envs=4, rollout_len=25, critic_hidden=16, hidden=16),
    "udan": dict(VALUE_SMOKE, torso="mlp", total_steps=160, rollout_len=10, buffer_size=400, batch_size=4,
                 hidden=16, group_size=2, max_groups=2),
}
# the paper's protocol: every algorithm learns from the team's reward (VDN, QMIX and GCTDE-UDAN always do)
TEAM = {"dqn": dict(team_reward=True), "coma": dict(reward_alpha=0.0)}
SMOKE_NOTE = "a tiny world and budget that check the pipeline; its numbers mean nothing"
FAST_NOTE = "a first look at a few hundred episodes, not the paper's budget"


def figure_profiles(settings: Mapping[str, tuple[str, ...]], tests: tuple[str, ...], episodes: int, steps: int,
                    fast_episodes: int, rollout_len: int, smoke_world: Mapping, fast_world: Mapping, fast_note: str,
                    eval_episodes: tuple[int, int, int] = (64, 16, 2)) -> dict[str, Profile]:
    """Full (``episodes`` of ``steps`` env-steps per run, 5 seeds), fast (``fast_episodes`` on the world
    changed by ``fast_world``, whose episodes last ``fast_world.get("max_steps", steps)``, 2 seeds) and smoke
    profiles where every algorithm trains on its ``settings`` with the team's reward (:data:`TEAM`) and the
    same budget: env-steps, gradient steps
    per update and, in the full profile, transitions per gradient step (GCTDE-UDAN's fast run: half the
    env-steps); every model plays the ``tests`` on ``eval_episodes`` (full, fast, smoke) episodes each."""
    full, fast = episodes * steps, fast_episodes * fast_world.get("max_steps", steps)
    every = dict(settings)

    def value(total: int, **kw) -> dict:
        return dict(total_steps=total, num_envs=8, rollout_len=rollout_len, **kw)

    value_full = value(full, target_update=67, grad_steps=4, batch_size=64, eps_steps=full // 5)
    # GCTDE-UDAN samples whole stored sequences: as many as hold about the baselines' 64 transitions
    udan_batch = max(1, round(value_full["batch_size"] / rollout_len))
    value_fast = value(fast, target_update=20, learning_starts=8 * rollout_len * 10, eps_steps=fast * 2 // 5)
    return {
        "full": Profile(name="full", seeds=5, settings=every, eval_episodes=eval_episodes[0], budget_s=4 * 3600,
                        gif_steps=steps, tests=tests,
                        learner={**{a: value_full for a in VALUE}, "dqn": dict(value_full, **TEAM["dqn"]),
                                 "coma": dict(total_steps=full, **TEAM["coma"]),
                                 "udan": dict(value_full, batch_size=udan_batch)}),
        "fast": Profile(name="fast", seeds=2, settings=every, eval_episodes=eval_episodes[1], budget_s=300,
                        gif_steps=100, world=dict(fast_world), tests=tests, note=f"{FAST_NOTE}: {fast_note}",
                        learner={**{a: value_fast for a in VALUE}, "dqn": dict(value_fast, **TEAM["dqn"]),
                                 "coma": dict(total_steps=fast, **TEAM["coma"]),
                                 "udan": dict(value_fast, batch_size=8, grad_steps=4, total_steps=fast // 2)}),
        "smoke": Profile(name="smoke", seeds=2, settings=every, eval_episodes=eval_episodes[2], budget_s=60,
                         gif_steps=10, world=dict(smoke_world), tests=tests, fast_compile=True, learner=SMOKE_LEARNERS,
                         note=SMOKE_NOTE),
    }


def figure_experiment(*, name: str, figure: str, world: str, option: str, setting: str, n_max: int, unit: str,
                      seed: int, profiles: Mapping[str, Profile], paper: Mapping[str, str],
                      observations: tuple[str, ...], choices: tuple[str, ...]) -> Experiment:
    """A Fig. 5 panel: every algorithm on ``setting`` (a count or range of the world option ``option`` on
    ``n_max`` slots), tested on episodes of the same setting drawn by ``seed``; ``paper`` gives the figure's
    words per algorithm."""
    lo, _, hi = setting.partition("-")
    counts = (int(lo), int(hi or lo))
    return Experiment(
        name=name, title=f"Fig. {figure}, GCTDE-UDAN on Cooperative {world.title()}", world_name=world, algos=ALGOS,
        tests=(Test(setting, {option: counts if hi else counts[0], "n_max": n_max}, seed=seed),),
        table=TableSpec(
            title=f"Fig. {figure}: average per-{unit} episode reward, Cooperative {world.title()} ({setting} {unit}s)",
            test=setting, columns=(setting,), paper={a: {setting: words} for a, words in paper.items()},
            caption=f"Paper: what Fig. {figure} of the GCTDE-UDAN paper shows (no numbers are given).",
            observations=observations),
        profiles=profiles, setting_world=count_settings(option, n_max, unit), unit=f"{unit}s",
        metric=f"average per-{unit} episode reward", gif=f"{world}.gif", choices=choices)


PHYSICAL = tuple(a for a in ALGOS if a.name != "coma")  # Figs. 7-8 compare UDAN with QMIX, VDN and DQN
BASELINE_AGENTS = "3"  # the physical experiments' baselines train with 3 agents


CELL_AXES = dict(test="cells", rows="n_obstacles", columns="n_agents")  # the physical tables' layout


def cells_experiment(*, name: str, table: str, world: str, label: str, agents: tuple[int, int],
                     obstacles: tuple[int, int], seed: int, eval_episodes: tuple[int, int, int],
                     paper: Mapping[tuple[int, int], float], observations: tuple[str, ...], choices: tuple[str, ...],
                     caption: str, episodes: int = 20_000, steps: int = 50,
                     more_tables: tuple[CellTable, ...] = ()) -> Experiment:
    """A physical experiment of the GCTDE-UDAN paper: DQN, VDN and QMIX on 3 agents, GCTDE-UDAN on
    ``agents`` (a range drawn per episode), all on ``agents[1]`` slots, with ``episodes`` of ``steps`` per run
    (fast: a fifth), tested on ``eval_episodes`` (full, fast, smoke) drawn with every agent count in ``agents``
    and obstacle count in ``obstacles`` and reported per cell (the paper's table ``table``: rows obstacles,
    columns agents; ``paper`` its GCTDE-UDAN numbers by (obstacles, agents)); ``label`` names the world in
    titles, ``choices`` are the world's own (the shared ones are added); ``more_tables`` are further cell
    tables (on :data:`CELL_AXES`, e.g. of a world metric)."""
    n_max = agents[1]
    udan = f"{agents[0]}-{agents[1]}"
    span = f"{agents[0]}-{agents[1]} agents and {obstacles[0]}-{obstacles[1]} obstacles"
    cells = Test("cells", {"n_agents": agents, "n_obstacles": obstacles, "n_max": n_max}, seed=seed,
                 cells=("n_agents", "n_obstacles"))
    profiles = figure_profiles({**{a: (BASELINE_AGENTS,) for a in VALUE}, "udan": (udan,)}, ("cells",),
                               episodes=episodes, steps=steps, fast_episodes=episodes // 5, rollout_len=steps // 2,
                               smoke_world=dict(max_steps=20), fast_world={}, eval_episodes=eval_episodes,
                               fast_note="a fifth of the full budget")
    shared = (f"baselines (DQN, VDN, QMIX) train with {BASELINE_AGENTS} agents, GCTDE-UDAN with {udan} drawn per "
              f"episode, all on {n_max} slots; {obstacles[0]}-{obstacles[1]} obstacles drawn per episode",
              f"the test: the same episodes for every model, drawn with {span}, grouped by their counts",
              "every algorithm learns from the team's reward (DQN the sum, COMA the mean, the mixers the sum)",
              f"the budget is in env-steps, equal for every algorithm: {episodes:,} episodes of {steps} steps in the "
              f"full profile")
    return Experiment(
        name=name, title=f"{table}, GCTDE-UDAN on {label}", world_name=world, algos=PHYSICAL, tests=(cells,),
        table=TableSpec(
            title=f"{table} (all cells): average per-agent episode reward, {label} ({span})",
            test="cells", columns=(BASELINE_AGENTS, udan),
            paper={**{a: {BASELINE_AGENTS: "below GCTDE-UDAN (no numbers)"} for a in VALUE},
                   "udan": {udan: round(float(np.mean(list(paper.values()))), 2)}},
            caption=f"Columns: the training agent count (baselines) or range (GCTDE-UDAN). Paper: the mean of "
                    f"the legible cells of its {table}; it gives the baselines as bars only.",
            observations=observations),
        cell_tables=(CellTable(name="score", title=f"{table}: average agent score by obstacles and agents",
                               **CELL_AXES, paper={"udan": dict(paper)}, caption=caption,
                               observations=observations), *more_tables),
        profiles=profiles, setting_world=count_settings("n_agents", n_max), unit="agents",
        metric="average per-agent episode reward", gif=f"{world}.gif", choices=(*shared, *choices))
