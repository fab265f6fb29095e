"""Table V and Fig. 7 of the GCTDE-UDAN paper on Surrounded: the agents close in on a fleeing target.

    python -m jaxmarl_lab exp run surround                    # full: 20,000 episodes of 50 steps per run, 5 seeds
    python -m jaxmarl_lab exp run surround --profile fast     # a first look
    python -m jaxmarl_lab exp run surround --profile smoke    # CI: tiny budget, checks the pipeline
    make exp-surround                                         # = full; FAST=1 make exp-surround = fast

DQN, VDN and QMIX train with 3 agents, GCTDE-UDAN with 1-4 agents drawn per episode (4 slots for
all), every one with 0-10 obstacles drawn per episode, the same budget in env-steps and the same
seeds. Every model then plays the same test episodes, drawn with 1-4 agents and 0-10 obstacles,
and its score is reported per (obstacles, agents) cell beside the paper's Table V (``table.md``,
``cells.csv``, ``heatmap_score.png``) and per agent count as Fig. 7's bars (``bars_score.png``);
the target's episode score is Table V's lower half (``heatmap_target.png``, ``bars_target.png``).
The score is the greedy policy's mean per-agent episode return. The target flees.
"""

from __future__ import annotations

from experiments.udan_common import CELL_AXES, cells_experiment
from jaxmarl_lab.experiment.spec import CellTable

AGENTS, OBSTACLES = (1, 4), (0, 10)
# Table V, upper half: average agent score by obstacles (rows 0-9) and agents (1-4)
TABLE_V = {
    0: (29.329, 28.277, 26.937, 28.677), 1: (30.077, 29.502, 27.844, 29.727), 2: (30.279, 29.620, 28.025, 28.959),
    3: (30.101, 29.434, 27.841, 28.182), 4: (29.634, 29.128, 27.756, 26.640), 5: (29.305, 29.004, 27.288, 26.164),
    6: (29.095, 28.069, 27.207, 25.370), 7: (28.585, 27.770, 26.798, 25.147), 8: (27.691, 27.377, 26.565, 24.527),
    9: (28.194, 27.530, 26.238, 25.080),
}
# Table V, lower half ("goal score"): the target's score, same layout
TABLE_V_TARGET = {
    0: (-36.838, -35.369, -34.354, -34.289), 1: (-36.873, -36.045, -34.806, -34.907),
    2: (-38.788, -37.626, -35.659, -36.771), 3: (-37.999, -37.547, -36.698, -36.281),
    4: (-38.390, -37.578, -35.942, -34.514), 5: (-37.238, -36.996, -35.842, -33.820),
    6: (-37.364, -36.697, -34.796, -32.854), 7: (-36.974, -35.799, -34.545, -32.430),
    8: (-35.447, -35.290, -34.319, -32.231), 9: (-37.737, -35.367, -34.150, -32.514),
}
PAPER = {(o, a + 1): v for o, row in TABLE_V.items() for a, v in enumerate(row)}
PAPER_TARGET = {(o, a + 1): v for o, row in TABLE_V_TARGET.items() for a, v in enumerate(row)}
CHOICES = (
    "0-10 obstacles, as in the prose (Table V has rows 0-9)",
    "the rules of envs_jax/surround.py: +1 per step edge-adjacent to the target, -1 every 4th step away",
    "the target flees (the world's default scripted opponent)",
    "Table V's lower half ('goal score') is the target's episode score here: -1 per step that ends with an agent "
    "adjacent to it (0 to -50); the paper's -32 to -39, less negative with more agents, follows from no reading "
    "of the rules (reference/paper_details.md item 3)",
)

EXPERIMENT = cells_experiment(
    name="surround", table="Table V", world="surround", label="Surrounded", agents=AGENTS, obstacles=OBSTACLES,
    seed=40_000,
    eval_episodes=(4_096, 1_024, 88),
    paper=PAPER,
    observations=("Compared with the baselines, GCTDE-UDAN scores higher (Fig. 7) and varies little across agent",
                  "counts; with few obstacles four agents surround the target, with many the agents use the",
                  "terrain and a fourth agent has nothing to do, so the score drops."),
    choices=CHOICES,
    caption="Paper: Table V of the GCTDE-UDAN paper (GCTDE-UDAN only; no row for 10 obstacles).",
    more_tables=(CellTable(
        name="target", title="Table V (lower half): the target's score by obstacles and agents", **CELL_AXES,
        metric="target_score", label="target's episode score", higher_is_better=False, paper={"udan": PAPER_TARGET},
        caption="The target loses 1 per step that ends with an agent beside it: the more negative, the longer "
                "the agents held it. Paper: Table V's 'goal score' rows (GCTDE-UDAN only; no row for 10 obstacles), "
                "whose scale no reading of the rules gives."),),
)
