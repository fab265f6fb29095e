"""Table II of the GCTDE-UDAN paper on Cooperative Pursuit: baselines on fixed wolf counts, UDAN on 8-20.

    python -m jaxmarl_lab exp run pursuit                    # full: the paper's budget, ~1400 episodes per run
    python -m jaxmarl_lab exp run pursuit --profile fast     # a first look (10 wolves on a 30 x 30 map)
    python -m jaxmarl_lab exp run pursuit --profile smoke    # CI: tiny world and budget, checks the pipeline
    make exp-pursuit                                         # = full; FAST=1 make exp-pursuit = fast

DQN, VDN, QMIX and COMA train on 10, 15 and 20 wolves (``n_max=20`` wolf slots), GCTDE-UDAN on
8-20 wolves drawn per episode. Every seed's greedy policy plays the same test episodes with 8-20
wolves (the paper's test) and, where its parameter shapes do not depend on the number of slots, with
25 and 30 wolves; communicating learners also play the 8-20 episodes with every code 0. The score is
the mean per-wolf episode return of the greedy policy, the paper's "average per-wolf episode reward".
The sheep move uniformly at random (the world's default opponent); QMIX on 15 wolves and GCTDE-UDAN also
train and play against fleeing sheep (``"15 flee"``, ``"8-20 flee"``, the test ``"8-20 flee"``). Every
algorithm learns from the team's reward on the same budget (:data:`CHOICES`).

The choices where the paper is silent or the budget forced one are :data:`CHOICES` (also in
``config.json``); the measurements behind them are in the README's Table II section.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from experiments.udan_common import ALGOS, FAST_NOTE, SMOKE_LEARNERS, SMOKE_NOTE, TEAM
from jaxmarl_lab.experiment import Experiment, MetricTable, Profile, TableSpec, Test, Variant, parse_count

CHOICES = (
    "the paper's protocol: every algorithm learns from the team's reward (DQN the wolves' sum, COMA their mean, "
    "VDN, QMIX and GCTDE-UDAN the sum through their mixers); the budget is in env-steps: 420,000 per run, 1,400 "
    "episodes of 300 steps",
    "value learners and GCTDE-UDAN alike: 8 envs x 30 steps per update (1.25 updates per episode), 4 gradient steps "
    "per update on about 64 transitions (GCTDE-UDAN: 2 stored 30-step sequences), the target copied every 67 updates",
    "COMA at pymarl's settings: a 128-unit critic, epsilon-mixed policies (0.5 -> 0.01 over 100,000 env-steps), "
    "4 critic steps per update of 16 envs x 30 steps (3,500 critic steps per run), the target critic copied every "
    "200 critic steps",
    "GCTDE-UDAN in two readings of the paper's training: a monotonic mixer per group (`8-20`, the default) and one "
    "mixer over every wolf (`8-20 global`)",
    "QMIX's mixer and COMA's critic read the world's global state: the 100 x 100 map pooled to 10 x 10 blocks "
    "(wall, wolf and sheep cover per block) and the live counts (`minimap=0`: no state)",
    "the sheep move uniformly at random (the world's default opponent); the rows trained and tested against fleeing "
    "sheep (`opponent=\"flee\"`) are QMIX on 15 wolves (the paper's best baseline) and GCTDE-UDAN",
    "no hyperparameter is tuned per algorithm: every one comes from the world's preset, the settings above, or "
    "pymarl's COMA, so nothing is chosen on the test episodes",
    "5 seeds per run; the confidence intervals are Student's t over seeds (with 5 seeds a bootstrap interval is "
    "too narrow)",
)
N_MAX = 20  # wolf slots of the training worlds and of the 8-20 test
N_MAX_WIDE = 30  # wolf slots of the 25- and 30-wolf tests
BASELINES = ("dqn", "vdn", "qmix", "coma")
# a setting's word after its wolf count -> (its world's options, its learner's options)
TAGS = {"flee": ({"opponent": "flee"}, {}), "global": ({}, {"mixing": "global"})}

PAPER = {  # Table II: average per-wolf episode reward on 8-20 test wolves, by training count
    "dqn": {"10": 8.5, "15": 7.91, "20": 6.26},
    "vdn": {"10": 7.5, "15": 14.32, "20": 3.03},
    "qmix": {"10": 43.98, "15": 46.18, "20": 34.35},
    "coma": {"10": -0.71, "15": -0.68, "20": -0.73},
    "udan": {"8-20": 71.0, "8-20 global": 71.0},  # the paper's one number for both readings of its training
}


def setting_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """Baselines train on a wolf count ``"10"``, GCTDE-UDAN on a range ``"8-20"`` (on 30 slots if its
    parameters depend on the slots, so that it can still be tested on 25 and 30 wolves); a word after the count
    (:data:`TAGS`) adds its world options (``"15 flee"``: against fleeing sheep)."""
    count, _, tag = setting.partition(" ")
    if (algo == "udan") != ("-" in count) or (tag == "global" and algo != "udan"):
        return None
    if tag and tag not in TAGS:
        raise ValueError(f"bad pursuit setting {setting!r}: a wolf count or range, then optionally one of {list(TAGS)}")
    lo, hi = parse_count(count, N_MAX, "wolf")
    world = TAGS[tag][0] if tag else {}
    if "-" not in count:
        return {"n_wolves": lo, "n_max": N_MAX, **world}
    return {"n_wolves": (lo, hi), "n_max": N_MAX_WIDE if slot_dependent else N_MAX, **world}


def setting_learner(algo: str, setting: str) -> dict:
    """A setting's word's learner options (:data:`TAGS`): ``"8-20 global"`` is GCTDE-UDAN with one mixer over every
    wolf instead of one per group."""
    tag = setting.partition(" ")[2]
    return dict(TAGS[tag][1]) if tag in TAGS else {}


def silenced(config: Any) -> Any | None:
    """``config`` with communication off (every code 0, same parameters), or None if it does not communicate."""
    if getattr(config, "communicate", None) is True:
        return dataclasses.replace(config, communicate=False)
    return None


_VALUE_FULL = dict(total_steps=420_000, num_envs=8, rollout_len=30, target_update=67, grad_steps=4, batch_size=64)
# pymarl's COMA (coma.yaml): 128-unit critic, epsilon 0.5 -> 0.01 over 100k steps, target every 200 critic steps
_COMA = dict(critic_hidden=128, eps_start=0.5, eps_end=0.01, eps_steps=100_000, critic_steps=4, target_update=50,
             **TEAM["coma"])
_VALUE_FAST = dict(total_steps=144_000, num_envs=8, rollout_len=30, target_update=20, learning_starts=2_400,
                   eps_steps=54_000)


# a 30 x 30 map and 100-step episodes: on the paper's 100 x 100 map the wolves rarely meet a sheep within minutes
FAST_WORLD = dict(map_size=30, max_steps=100)


def _on(counts: tuple[str, ...], udan: tuple[str, ...] = ("8-20",)) -> dict[str, tuple[str, ...]]:
    return {**{a: counts for a in BASELINES}, "udan": udan}


def _team(value: dict) -> dict[str, dict]:
    """The value learners' options, DQN's on the team's reward."""
    return {"dqn": dict(value, **TEAM["dqn"]), "vdn": value, "qmix": value}


PROFILES = {
    "full": Profile(
        name="full", seeds=5, settings={**_on(("10", "15", "20"), ("8-20", "8-20 global", "8-20 flee")),
                                        "qmix": ("10", "15", "20", "15 flee")},
        eval_episodes=128, budget_s=3600, gif_steps=300, tests=("8-20", "25", "30", "8-20 flee"),
        learner={**_team(_VALUE_FULL), "coma": dict(total_steps=420_000, **_COMA),
                 "udan": dict(_VALUE_FULL, batch_size=2)},
    ),
    "fast": Profile(
        name="fast", seeds=2, settings=_on(("10",)), eval_episodes=16, budget_s=300, gif_steps=100,
        tests=("8-20",), variants=False, world=FAST_WORLD,
        learner={**_team(_VALUE_FAST), "coma": dict(total_steps=72_000, **dict(_COMA, eps_steps=24_000)),
                 # the same env-steps as the others, like for like
                 "udan": dict(_VALUE_FAST, batch_size=2)},
        note=FAST_NOTE,
    ),
    "smoke": Profile(
        name="smoke", seeds=2, settings=_on(("10",)), eval_episodes=2, budget_s=60, gif_steps=10,
        world=dict(map_size=40, max_steps=50), tests=("8-20", "30"), fast_compile=True,
        learner=SMOKE_LEARNERS, note=SMOKE_NOTE,
    ),
}

EXPERIMENT = Experiment(
    name="pursuit",
    title="Table II, GCTDE-UDAN on Cooperative Pursuit",
    world_name="pursuit",
    algos=ALGOS,
    tests=(Test("8-20", {"n_wolves": (8, 20), "n_max": N_MAX}, seed=10_000),
           Test("25", {"n_wolves": 25, "n_max": N_MAX_WIDE}, seed=10_001),
           Test("30", {"n_wolves": 30, "n_max": N_MAX_WIDE}, seed=10_002),
           Test("8-20 flee", {"n_wolves": (8, 20), "n_max": N_MAX, "opponent": "flee"}, seed=10_003)),
    variants=(Variant("8-20 silent", "8-20", silenced, column="test 8-20, codes 0", gain="gain of the codes",
                      title="Communication at test time (same models and 8-20 test episodes, every code 0)"),),
    table=TableSpec(
        title="Table II: average per-wolf episode reward, Cooperative Pursuit (test: 8-20 wolves)",
        test="8-20", columns=("10", "15", "20", "8-20", "8-20 global"), paper=PAPER, ordering=True,
        caption="Columns: the training wolf count (baselines) or range (GCTDE-UDAN; `8-20 global`: one mixer over "
                "every wolf instead of one per group); paper: Table II of the GCTDE-UDAN paper. Every algorithm "
                "learns from the team's reward. The sheep move uniformly at random; the rows trained against "
                "fleeing sheep are in the table of every test setting, on the test `8-20 flee`."),
    metric_tables=(MetricTable(
        name="attacks", title="Attacks of the greedy wolves (test 8-20): per episode, all wolves together",
        test="8-20", rows=(("hits on sheep", "hits"), ("missed attacks", "misses")),
        caption="A random wolf misses about 184 attacks for 0.17 hits per episode."),),
    train_metrics=("entropy",),
    profiles=PROFILES,
    setting_world=setting_world,
    setting_learner=setting_learner,
    unit="wolves",
    metric="average per-wolf episode reward",
    gif="wolves.gif",
    line_styles={"10": ":", "15": "--", "20": "-"},
    choices=CHOICES,
)
