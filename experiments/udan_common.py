"""What the GCTDE-UDAN paper's experiments share: its five algorithms, the smoke budgets, and Fig. 5's
declaration (one training setting for every algorithm, the training curves as the figure, the greedy
policy's return as the table, the paper's words beside ours). Not an experiment itself (no ``EXPERIMENT``)."""

from __future__ import annotations

from collections.abc import Mapping

from jaxmarl_lab.experiment import Algo, Experiment, Profile, TableSpec, Test, count_settings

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
SMOKE_NOTE = "a tiny world and budget that check the pipeline; its numbers mean nothing"
FAST_NOTE = "a first look at a few hundred episodes, not the paper's budget"


def figure_profiles(setting: str, episodes: int, steps: int, fast_episodes: int, rollout_len: int,
                    smoke_world: Mapping, fast_world: Mapping, fast_note: str) -> dict[str, Profile]:
    """Full (``episodes`` of ``steps`` env-steps per run, 5 seeds), fast (``fast_episodes`` on the world
    changed by ``fast_world``, whose episodes last ``fast_world["max_steps"]``, 2 seeds) and smoke profiles
    where every algorithm trains on ``setting`` with the same budget: env-steps, gradient steps per update and,
    in the full profile, transitions per gradient step (GCTDE-UDAN's fast run: half the env-steps)."""
    full, fast = episodes * steps, fast_episodes * fast_world.get("max_steps", steps)

    def value(total: int, **kw) -> dict:
        return dict(total_steps=total, num_envs=8, rollout_len=rollout_len, **kw)

    value_full = value(full, target_update=67, grad_steps=4, batch_size=64, eps_steps=full // 5)
    # GCTDE-UDAN samples whole stored sequences: as many as hold about the baselines' 64 transitions
    udan_batch = max(1, round(value_full["batch_size"] / rollout_len))
    value_fast = value(fast, target_update=20, learning_starts=8 * rollout_len * 10, eps_steps=fast * 2 // 5)
    every = {a: (setting,) for a in NAMES}
    return {
        "full": Profile(name="full", seeds=5, settings=every, eval_episodes=64, budget_s=4 * 3600, gif_steps=steps,
                        tests=(setting,),
                        learner={**{a: value_full for a in VALUE}, "coma": dict(total_steps=full),
                                 "udan": dict(value_full, batch_size=udan_batch)}),
        "fast": Profile(name="fast", seeds=2, settings=every, eval_episodes=16, budget_s=300, gif_steps=100,
                        world=dict(fast_world), tests=(setting,), note=f"{FAST_NOTE}: {fast_note}",
                        learner={**{a: value_fast for a in VALUE}, "coma": dict(total_steps=fast),
                                 "udan": dict(value_fast, batch_size=8, grad_steps=4, total_steps=fast // 2)}),
        "smoke": Profile(name="smoke", seeds=2, settings=every, eval_episodes=2, budget_s=60, gif_steps=10,
                         world=dict(smoke_world), tests=(setting,), fast_compile=True, learner=SMOKE_LEARNERS,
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
