"""Fig. 5(b) of the GCTDE-UDAN paper on Cooperative Queue: GCTDE-UDAN and the baselines on 3-5 agents.

    python -m jaxmarl_lab exp run queue                    # full: the paper's ~5000 episodes per run
    python -m jaxmarl_lab exp run queue --profile fast     # a first look in a few minutes
    python -m jaxmarl_lab exp run queue --profile smoke    # CI: tiny world and budget, checks the pipeline
    make exp-queue                                         # = full; FAST=1 make exp-queue = fast

Every algorithm trains on 3-5 agents drawn per episode (5 slots) with the world's team reward, the
same budget in env-steps and the same number of seeds; the curves are the training return (the
paper's figure), the table the greedy policy's mean per-agent episode return on the same test
episodes. The paper gives no numbers for this figure, only what it shows: its words stand in the
table's paper column.
"""

from __future__ import annotations

import sys

from jaxmarl_lab.experiment import Algo, Experiment, Profile, TableSpec, Test, count_settings

N_MAX = 5
SETTING = "3-5"
ALGOS = ("dqn", "vdn", "qmix", "coma", "udan")
CHOICES = (
    "3-5 agents drawn per episode (the paper mentions 3- and 5-agent scenarios) on 5 slots",
    "the line: every active agent in one contiguous row or column (MAgent's in_a_line), see envs_jax/queue.py",
    "the budget is in env-steps, equal for every algorithm: 5,000 episodes of 300 steps in the full profile",
)

PAPER = {  # Fig. 5(b): what the figure shows of each algorithm (no numbers are given)
    "dqn": {SETTING: "poor"}, "vdn": {SETTING: "poor"}, "qmix": {SETTING: "poor"},
    "coma": {SETTING: "good"}, "udan": {SETTING: "state of the art"},
}

_VALUE_SMOKE = dict(total_steps=600, num_envs=4, rollout_len=25, target_update=2, learning_starts=100,
                    eps_steps=300, buffer_size=600, batch_size=16, hidden=16)
_VALUE_FAST = dict(total_steps=60_000, num_envs=8, rollout_len=30, target_update=20, learning_starts=2_400,
                   eps_steps=24_000)
_VALUE_FULL = dict(total_steps=1_500_000, num_envs=8, rollout_len=30, target_update=67, grad_steps=4,
                   batch_size=64, eps_steps=300_000)
_ALL = {a: (SETTING,) for a in ALGOS}

PROFILES = {
    "full": Profile(
        name="full", seeds=5, settings=_ALL, eval_episodes=64, budget_s=4 * 3600, gif_steps=300, tests=(SETTING,),
        learner={"dqn": _VALUE_FULL, "vdn": _VALUE_FULL, "qmix": _VALUE_FULL,
                 "coma": dict(total_steps=1_500_000), "udan": dict(_VALUE_FULL, batch_size=8, grad_steps=8)},
    ),
    "fast": Profile(
        name="fast", seeds=2, settings=_ALL, eval_episodes=16, budget_s=300, gif_steps=100, tests=(SETTING,),
        learner={"dqn": _VALUE_FAST, "vdn": _VALUE_FAST, "qmix": _VALUE_FAST, "coma": dict(total_steps=60_000),
                 "udan": dict(_VALUE_FAST, batch_size=8, grad_steps=4, total_steps=30_000)},
        note="a first look at a few hundred episodes, not the paper's budget",
    ),
    "smoke": Profile(
        name="smoke", seeds=2, settings=_ALL, eval_episodes=2, budget_s=60, gif_steps=10,
        world=dict(map_size=12, max_steps=25), tests=(SETTING,), fast_compile=True,
        learner={"dqn": _VALUE_SMOKE, "vdn": _VALUE_SMOKE, "qmix": _VALUE_SMOKE,
                 "coma": dict(total_steps=200, num_envs=4, rollout_len=25, critic_hidden=16, hidden=16),
                 "udan": dict(_VALUE_SMOKE, total_steps=160, rollout_len=10, buffer_size=400, batch_size=4,
                              group_size=2, max_groups=2)},
        note="a tiny world and budget that check the pipeline; its numbers mean nothing",
    ),
}

EXPERIMENT = Experiment(
    name="queue",
    title="Fig. 5(b), GCTDE-UDAN on Cooperative Queue",
    world_name="queue",
    algos=(Algo("dqn", "DQN", "tab:blue"), Algo("vdn", "VDN", "tab:orange"), Algo("qmix", "QMIX", "tab:green"),
           Algo("coma", "COMA", "tab:purple"), Algo("udan", "GCTDE-UDAN", "tab:red", emphasis=True)),
    tests=(Test(SETTING, {"n_agents": (3, 5), "n_max": N_MAX}, seed=20_000),),
    table=TableSpec(
        title="Fig. 5(b): average per-agent episode reward, Cooperative Queue (3-5 agents)",
        test=SETTING, columns=(SETTING,), paper=PAPER,
        caption="Paper: what Fig. 5(b) of the GCTDE-UDAN paper shows (no numbers are given).",
        observations=("COMA achieves good results and DQN and the other baselines perform poorly (every agent must",
                      "cooperate); the curves fluctuate strongly (a strategy for three agents transfers badly to",
                      "five); GCTDE-UDAN still achieves the state of the art.")),
    profiles=PROFILES,
    setting_world=count_settings("n_agents", N_MAX),
    metric="average per-agent episode reward",
    gif="queue.gif",
    choices=CHOICES,
)

if __name__ == "__main__":
    from jaxmarl_lab.experiment.cli import main, setup_xla

    setup_xla()
    main(["run", "queue", *sys.argv[1:]])
