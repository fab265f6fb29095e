"""Table VI and Fig. 8 of the GCTDE-UDAN paper on Find-water: every agent must reach a water source of its own.

    python -m jaxmarl_lab exp run findwater                    # full: 20,000 episodes of 50 steps per run, 5 seeds
    python -m jaxmarl_lab exp run findwater --profile fast     # a first look
    python -m jaxmarl_lab exp run findwater --profile smoke    # CI: tiny budget, checks the pipeline
    make exp-findwater                                         # = full; FAST=1 make exp-findwater = fast

DQN, VDN and QMIX train with 3 agents, GCTDE-UDAN with 1-5 agents drawn per episode (5 slots for
all), every one with 0-14 obstacles drawn per episode, the same budget in env-steps and the same
seeds. Every model then plays the same test episodes, drawn with 1-5 agents and 0-14 obstacles,
and its score is reported per (obstacles, agents) cell beside the paper's Table VI (``table.md``,
``cells.csv``, ``heatmap_score.png``) and per agent count as Fig. 8's bars (``bars_score.png``).
The score is the greedy policy's mean per-agent episode return (+1 per step on a source).
"""

from __future__ import annotations

from experiments.udan_common import cells_experiment

AGENTS, OBSTACLES = (1, 5), (0, 14)
# Table VI: average agent score by walls and agents (1-5); rows 2, 3, 6 and 7 are illegible, the row printed
# "2" between 1 and 5 is taken as 4, and two cells of row 8 are illegible
TABLE_VI = {
    0: (42.0, 41.5, 41.954, 42.220, 41.749), 1: (42.0, 41.413, 41.850, 41.990, 41.548),
    4: (41.647, 41.25, 41.365, 41.45, 41.132), 5: (41.68, 41.30, 41.085, 41.137, 40.710),
    8: (40.865, None, 40.071, 39.03, None), 9: (40.0, 40.127, 38.960, 39.038, 38.364),
    10: (40.490, 39.343, 39.933, 36.53, 38.145), 11: (37.865, 38.0, 35.648, 36.615, 37.180),
    12: (38.491, 37.27, 35.660, 35.135, 36.345), 13: (37.314, 35.598, 37.679, 34.647, 35.944),
    14: (32.588, 32.63, 32.549, 30.656, 32.992),
}
PAPER = {(o, a + 1): v for o, row in TABLE_VI.items() for a, v in enumerate(row) if v is not None}
CHOICES = (
    "obstacles only in the obstacle area, where they may cut agents off from every source",
    "the reward (the paper's is cut off): +1 per agent per step on a water source, 50-step episodes, "
    "see envs_jax/find_water.py",
    "as many sources as agents; one body per cell, so a source serves one agent at a time",
)

EXPERIMENT = cells_experiment(
    name="findwater", table="Table VI", world="find_water", label="Find-water", agents=AGENTS, obstacles=OBSTACLES,
    seed=50_000,
    eval_episodes=(6_000, 1_500, 150),
    paper=PAPER,
    observations=("The agent count has no consistent effect; the baselines, which learned only three agents'",
                  "cooperation, fluctuate wildly across counts while GCTDE-UDAN hardly fluctuates, and at three",
                  "agents GCTDE-UDAN scores about the same as QMIX, the best baseline."),
    choices=CHOICES,
    caption="Paper: Table VI of the GCTDE-UDAN paper (GCTDE-UDAN only; rows 2, 3, 6, 7 and two cells of row 8 "
            "are illegible; the row printed '2' after row 1 is taken as 4).",
)
