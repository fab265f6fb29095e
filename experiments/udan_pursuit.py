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
The sheep move uniformly at random (the world's default opponent).

The choices where the paper is silent or the budget forced one are :data:`CHOICES` (also in
``config.json``); the measurements behind them are in the README's Table II section.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from experiments.udan_common import ALGOS, FAST_NOTE, SMOKE_LEARNERS, SMOKE_NOTE
from jaxmarl_lab.experiment import Experiment, Profile, TableSpec, Test, Variant, parse_count

CHOICES = (
    "the budget is in env-steps: 420,000 per run, 1,400 episodes of 300 steps",
    "value learners: 8 envs x 30 steps per update (1.25 updates per episode), each update 4 gradient steps on 64 "
    "transitions, the target copied every 67 updates",
    "COMA: its preset schedule (16 envs x 30 steps per update) with a 32-unit critic",
    "GCTDE-UDAN: the value learners' schedule and MLP torso, each update 8 gradient steps on 8 stored 30-step "
    "sequences (the fast profile: 4)",
    "2 seeds per run: an even number splits over the 2 host devices",
    "the sheep move uniformly at random (the world's default opponent)",
)
N_MAX = 20  # wolf slots of the training worlds and of the 8-20 test
N_MAX_WIDE = 30  # wolf slots of the 25- and 30-wolf tests
BASELINES = ("dqn", "vdn", "qmix", "coma")

PAPER = {  # Table II: average per-wolf episode reward on 8-20 test wolves, by training count
    "dqn": {"10": 8.5, "15": 7.91, "20": 6.26},
    "vdn": {"10": 7.5, "15": 14.32, "20": 3.03},
    "qmix": {"10": 43.98, "15": 46.18, "20": 34.35},
    "coma": {"10": -0.71, "15": -0.68, "20": -0.73},
    "udan": {"8-20": 71.0},
}


def setting_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """Baselines train on a wolf count ``"10"``, GCTDE-UDAN on a range ``"8-20"`` (on 30 slots if its
    parameters depend on the slots, so that it can still be tested on 25 and 30 wolves)."""
    if (algo == "udan") != ("-" in setting):
        return None
    lo, hi = parse_count(setting, N_MAX, "wolf")
    if "-" not in setting:
        return {"n_wolves": lo, "n_max": N_MAX}
    return {"n_wolves": (lo, hi), "n_max": N_MAX_WIDE if slot_dependent else N_MAX}


def silenced(config: Any) -> Any | None:
    """``config`` with communication off (every code 0, same parameters), or None if it does not communicate."""
    if getattr(config, "communicate", None) is True:
        return dataclasses.replace(config, communicate=False)
    return None


_VALUE_FULL = dict(total_steps=420_000, num_envs=8, rollout_len=30, target_update=67, grad_steps=4, batch_size=64)
_UDAN_FULL = dict(total_steps=420_000, torso="mlp", num_envs=8, rollout_len=30, batch_size=8, target_update=67,
                  learning_starts=5_000, eps_steps=150_000, buffer_size=20_000, grad_steps=8)
_VALUE_FAST = dict(total_steps=144_000, num_envs=8, rollout_len=30, target_update=20, learning_starts=2_400,
                   eps_steps=54_000)


# a 30 x 30 map and 100-step episodes: on the paper's 100 x 100 map the wolves rarely meet a sheep within minutes
FAST_WORLD = dict(map_size=30, max_steps=100)


def _on(counts: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    return {**{a: counts for a in BASELINES}, "udan": ("8-20",)}


PROFILES = {
    "full": Profile(
        name="full", seeds=2, settings=_on(("10", "15", "20")), eval_episodes=128, budget_s=3600, gif_steps=300,
        tests=("8-20", "25", "30"),
        learner={"dqn": _VALUE_FULL, "vdn": _VALUE_FULL, "qmix": _VALUE_FULL,
                 "coma": dict(total_steps=420_000, critic_hidden=32), "udan": _UDAN_FULL},
    ),
    "fast": Profile(
        name="fast", seeds=2, settings=_on(("10",)), eval_episodes=16, budget_s=300, gif_steps=100,
        tests=("8-20",), variants=False, world=FAST_WORLD,
        learner={"dqn": _VALUE_FAST, "vdn": _VALUE_FAST, "qmix": _VALUE_FAST,
                 "coma": dict(total_steps=72_000, critic_hidden=64),
                 "udan": dict(_UDAN_FULL, grad_steps=4, total_steps=24_000, target_update=5, learning_starts=960,
                              eps_steps=12_000)},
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
           Test("30", {"n_wolves": 30, "n_max": N_MAX_WIDE}, seed=10_002)),
    variants=(Variant("8-20 silent", "8-20", silenced, column="test 8-20, codes 0", gain="gain of the codes",
                      title="Communication at test time (same models and 8-20 test episodes, every code 0)"),),
    table=TableSpec(
        title="Table II: average per-wolf episode reward, Cooperative Pursuit (test: 8-20 wolves)",
        test="8-20", columns=("10", "15", "20", "8-20"), paper=PAPER,
        caption="Columns: the training wolf count (baselines) or range (GCTDE-UDAN); paper: Table II of the "
                "GCTDE-UDAN paper. The sheep move uniformly at random."),
    profiles=PROFILES,
    setting_world=setting_world,
    unit="wolves",
    metric="average per-wolf episode reward",
    gif="wolves.gif",
    line_styles={"10": ":", "15": "--", "20": "-"},
    choices=CHOICES,
)
