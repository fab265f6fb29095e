"""Fig. 5(b) of the GCTDE-UDAN paper on Cooperative Queue: GCTDE-UDAN and the baselines on 3-5 agents.

    python -m jaxmarl_lab exp run queue                    # full: the paper's ~5000 episodes per run, 5 seeds
    python -m jaxmarl_lab exp run queue --profile fast     # a first look
    python -m jaxmarl_lab exp run queue --profile smoke    # CI: tiny world and budget, checks the pipeline
    make exp-queue                                         # = full; FAST=1 make exp-queue = fast

Every algorithm trains on 3-5 agents drawn per episode (5 slots) with the world's team reward, the
same budget in env-steps and the same number of seeds; the curves are the training return (the
paper's figure), the table the greedy policy's mean per-agent episode return on the same test
episodes. The paper gives no numbers for this figure, only what it shows: its words stand in the
table's paper column.
"""

from __future__ import annotations

from experiments.udan_common import NAMES, figure_experiment, figure_profiles

SETTING = "3-5"
CHOICES = (
    "3-5 agents drawn per episode (the paper mentions 3- and 5-agent scenarios) on 5 slots",
    "the line: every active agent in one contiguous row or column (MAgent's in_a_line), see envs_jax/queue.py",
    "the budget is in env-steps, equal for every algorithm: 5,000 episodes of 300 steps in the full profile",
)

EXPERIMENT = figure_experiment(
    name="queue", figure="5(b)", world="queue", option="n_agents", setting=SETTING, n_max=5, unit="agent",
    seed=20_000,
    profiles=figure_profiles({a: (SETTING,) for a in NAMES}, (SETTING,), episodes=5_000, steps=300,
                             fast_episodes=2_000, rollout_len=30,
                             smoke_world=dict(map_size=12, max_steps=25), fast_world=dict(map_size=7, max_steps=50),
                             fast_note="a 7 x 7 map and 50-step episodes (on the paper's 30 x 30 map random agents "
                                       "never stand in one line, so there is nothing to learn from in minutes)"),
    paper={"dqn": "poor", "vdn": "poor", "qmix": "poor", "coma": "good", "udan": "state of the art"},
    observations=("COMA achieves good results and DQN and the other baselines perform poorly (every agent must",
                  "cooperate); the curves fluctuate strongly (a strategy for three agents transfers badly to",
                  "five); GCTDE-UDAN still achieves the state of the art."),
    choices=CHOICES,
)
