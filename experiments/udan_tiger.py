"""Fig. 5(c) of the GCTDE-UDAN paper on Cooperative Tiger: GCTDE-UDAN and the baselines on 8-20 tigers.

    python -m jaxmarl_lab exp run tiger                    # full: the paper's ~3500 episodes per run, 5 seeds
    python -m jaxmarl_lab exp run tiger --profile fast     # a first look
    python -m jaxmarl_lab exp run tiger --profile smoke    # CI: tiny world and budget, checks the pipeline
    make exp-tiger                                         # = full; FAST=1 make exp-tiger = fast

Every algorithm trains on 8-20 tigers drawn per episode (20 slots, as many deer) with the world's
rewards, the same budget in env-steps and the same number of seeds; the deer move uniformly at
random. The curves are the training return (the paper's figure), the table the greedy policy's
mean per-tiger episode return on the same test episodes. The paper gives no numbers for this
figure, only what it shows: its words stand in the table's paper column.
"""

from __future__ import annotations

from experiments.udan_common import NAMES, figure_experiment, figure_profiles

SETTING = "8-20"
CHOICES = (
    "8-20 tigers drawn per episode on 20 slots and as many deer (the paper gives no counts)",
    "tiger hp 8 without starvation (the paper's Table III; MAgent's tigers starve), see envs_jax/tiger.py",
    "the deer move uniformly at random (the world's default opponent)",
    "the budget is in env-steps, equal for every algorithm: 3,500 episodes of 200 steps in the full profile",
)

EXPERIMENT = figure_experiment(
    name="tiger", figure="5(c)", world="tiger", option="n_tigers", setting=SETTING, n_max=20, unit="tiger",
    seed=30_000,
    profiles=figure_profiles({a: (SETTING,) for a in NAMES}, (SETTING,), episodes=3_500, steps=200,
                             fast_episodes=1_200, rollout_len=25,
                             smoke_world=dict(map_size=20, max_steps=25), fast_world=dict(map_size=12, max_steps=50),
                             fast_note="a 12 x 12 map and 50-step episodes (on the paper's 50 x 50 map random tigers "
                                       "make a joint hit about once in 12,000 steps)"),
    paper={"dqn": "fails", "vdn": "far below UDAN", "qmix": "far below UDAN", "coma": "below UDAN",
           "udan": "highest"},
    observations=("Learning starts late: untrained tigers wipe out the deer without cooperating, so there is",
                  "no return; DQN cannot decompose the reward and fails; GCTDE-UDAN learns to wait for a",
                  "partner (and to let a deer recover) and ends far above QMIX and VDN."),
    choices=CHOICES,
)
