"""Fig. 5(c) of the GCTDE-UDAN paper on Cooperative Tiger: GCTDE-UDAN and the baselines on 8-20 tigers.

    python -m jaxmarl_lab exp run tiger                    # full: the paper's ~3500 episodes per run
    python -m jaxmarl_lab exp run tiger --profile fast     # a first look in a few minutes
    python -m jaxmarl_lab exp run tiger --profile smoke    # CI: tiny world and budget, checks the pipeline
    make exp-tiger                                         # = full; FAST=1 make exp-tiger = fast

Every algorithm trains on 8-20 tigers drawn per episode (20 slots, as many deer) with the world's
rewards, the same budget in env-steps and the same number of seeds; the deer move uniformly at
random. The curves are the training return (the paper's figure), the table the greedy policy's
mean per-tiger episode return on the same test episodes. The paper gives no numbers for this
figure, only what it shows: its words stand in the table's paper column.
"""

from __future__ import annotations

import sys

from jaxmarl_lab.experiment import Algo, Experiment, Profile, TableSpec, Test, count_settings

N_MAX = 20
SETTING = "8-20"
ALGOS = ("dqn", "vdn", "qmix", "coma", "udan")
CHOICES = (
    "8-20 tigers drawn per episode on 20 slots and as many deer (the paper gives no counts)",
    "tiger hp 8 without starvation (the paper's Table III; MAgent's tigers starve), see envs_jax/tiger.py",
    "the deer move uniformly at random (the world's default opponent)",
    "the budget is in env-steps, equal for every algorithm: 3,500 episodes of 200 steps in the full profile",
)

PAPER = {  # Fig. 5(c): what the figure shows of each algorithm (no numbers are given)
    "dqn": {SETTING: "fails"}, "vdn": {SETTING: "far below UDAN"}, "qmix": {SETTING: "far below UDAN"},
    "coma": {SETTING: "below UDAN"}, "udan": {SETTING: "highest"},
}

_VALUE_SMOKE = dict(total_steps=600, num_envs=4, rollout_len=25, target_update=2, learning_starts=100,
                    eps_steps=300, buffer_size=600, batch_size=16, hidden=16)
_VALUE_FAST = dict(total_steps=40_000, num_envs=8, rollout_len=25, target_update=20, learning_starts=2_000,
                   eps_steps=16_000)
_VALUE_FULL = dict(total_steps=700_000, num_envs=8, rollout_len=25, target_update=80, grad_steps=4,
                   batch_size=64, eps_steps=200_000)
_ALL = {a: (SETTING,) for a in ALGOS}

PROFILES = {
    "full": Profile(
        name="full", seeds=5, settings=_ALL, eval_episodes=64, budget_s=4 * 3600, gif_steps=200, tests=(SETTING,),
        learner={"dqn": _VALUE_FULL, "vdn": _VALUE_FULL, "qmix": _VALUE_FULL,
                 "coma": dict(total_steps=700_000), "udan": dict(_VALUE_FULL, batch_size=8, grad_steps=8)},
    ),
    "fast": Profile(
        name="fast", seeds=2, settings=_ALL, eval_episodes=16, budget_s=300, gif_steps=100, tests=(SETTING,),
        learner={"dqn": _VALUE_FAST, "vdn": _VALUE_FAST, "qmix": _VALUE_FAST, "coma": dict(total_steps=40_000),
                 "udan": dict(_VALUE_FAST, batch_size=8, grad_steps=4, total_steps=20_000)},
        note="a first look at a few hundred episodes, not the paper's budget",
    ),
    "smoke": Profile(
        name="smoke", seeds=2, settings=_ALL, eval_episodes=2, budget_s=60, gif_steps=10,
        world=dict(map_size=20, max_steps=25), tests=(SETTING,), fast_compile=True,
        learner={"dqn": _VALUE_SMOKE, "vdn": _VALUE_SMOKE, "qmix": _VALUE_SMOKE,
                 "coma": dict(total_steps=200, num_envs=4, rollout_len=25, critic_hidden=16, hidden=16),
                 "udan": dict(_VALUE_SMOKE, total_steps=160, rollout_len=10, buffer_size=400, batch_size=4,
                              group_size=2, max_groups=2)},
        note="a tiny world and budget that check the pipeline; its numbers mean nothing",
    ),
}

EXPERIMENT = Experiment(
    name="tiger",
    title="Fig. 5(c), GCTDE-UDAN on Cooperative Tiger",
    world_name="tiger",
    algos=(Algo("dqn", "DQN", "tab:blue"), Algo("vdn", "VDN", "tab:orange"), Algo("qmix", "QMIX", "tab:green"),
           Algo("coma", "COMA", "tab:purple"), Algo("udan", "GCTDE-UDAN", "tab:red", emphasis=True)),
    tests=(Test(SETTING, {"n_tigers": (8, 20), "n_max": N_MAX}, seed=30_000),),
    table=TableSpec(
        title="Fig. 5(c): average per-tiger episode reward, Cooperative Tiger (8-20 tigers)",
        test=SETTING, columns=(SETTING,), paper=PAPER,
        caption="Paper: what Fig. 5(c) of the GCTDE-UDAN paper shows (no numbers are given).",
        observations=("Learning starts late: untrained tigers wipe out the deer without cooperating, so there is",
                      "no return; DQN cannot decompose the reward and fails; GCTDE-UDAN learns to wait for a",
                      "partner (and to let a deer recover) and ends far above QMIX and VDN.")),
    profiles=PROFILES,
    setting_world=count_settings("n_tigers", N_MAX, "tiger"),
    unit="tigers",
    metric="average per-tiger episode reward",
    gif="tigers.gif",
    choices=CHOICES,
)

if __name__ == "__main__":
    from jaxmarl_lab.experiment.cli import main, setup_xla

    setup_xla()
    main(["run", "tiger", *sys.argv[1:]])
