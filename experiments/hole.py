"""Figs. 4-7 of the hole paper: per-agent Double DQN in the limited-resource hole world, view V = 2 against V = 4.

    python -m jaxmarl_lab exp run hole                    # full: 1,000 episodes of 500 steps per run, 2 seeds
    python -m jaxmarl_lab exp run hole --profile full_load  # the same with the agent's load observed (V2L, V4L)
    python -m jaxmarl_lab exp run hole --profile fast     # a first look on a 6 x 6 board
    python -m jaxmarl_lab exp run hole --profile smoke    # CI: tiny budget, checks the pipeline
    make exp-hole                                         # = full; FAST=1 make exp-hole = fast

Six agents, each with its own DDQN (the paper's CNN and hyperparameters, ``PRESETS["hole"]``), learn
on the hole world (``envs_jax/hole.py``) with a view of radius 2 or 4. The curves are the paper's
figures: the total reward per episode (every agent's return summed, ``curves_team_return.png``,
Figs. 4, 6 and 7) and the conflicts per episode (``curves_conflicts.png``, Fig. 5), both while
training, as in the paper; ``curves.png`` is the mean per-agent return. The table is the greedy
policy's mean per-agent return on test episodes of each run's own view. The paper reports that the
total reward grows over the first 1000 episodes with V = 2 and does not with V = 4.

The paper's observation does not tell an agent whether it carries a ball, and one that does walks over
the others (one ball each): a reactive Q-network cannot tell "fetch" from "deliver", and its greedy
policy ends up worse than random moves (the README's hole section has the figures). The settings
``V2L`` and ``V4L`` add the agent's own load as a channel (``observe_load=True``) and learn; the fast
profile trains ``V2`` against ``V2L``.
"""

from __future__ import annotations

from jaxmarl_lab.experiment import Algo, Experiment, Profile, TableSpec, Test

VIEWS = ("V2", "V4")  # the paper's observation
LOADED = ("V2L", "V4L")  # the same with the agent's own load as a fifth channel (observe_load=True)
EPISODE = 500  # steps
DDQN = dict(share_params=False)  # every agent its own network
# one gradient step per 64 env-steps (the paper: per 8), the rest the paper's: on 2 cores the paper's schedule takes
# about 10 hours per seed for its 5,000 episodes (the measured step time: README, hole section)
FULL = dict(DDQN, total_steps=1_000 * EPISODE, grad_steps=1)
# the fast profile: 3 agents and 3 balls on a 6 x 6 board, 50-step episodes; Adam 1e-3 and 4 gradient steps of 64 per
# update, a smaller CNN: the paper's settings learn nothing in minutes
FAST_WORLD = dict(map_size=8, n_agents=3, n_max=3, n_balls=3, max_steps=50)
FAST = dict(DDQN, total_steps=160_000, grad_steps=4, batch_size=64, buffer_size=20_000, learning_starts=640,
            lr=1e-3, optimizer="adam", torso="cnn:16x2s2,32x2", hidden=64, eps_schedule="linear", eps_steps=80_000,
            target_update=4)
SMOKE = dict(DDQN, total_steps=640, num_envs=4, rollout_len=8, grad_steps=1, batch_size=8, buffer_size=256,
             learning_starts=64, eps_steps=320, torso="cnn:4x2s2,4x2", hidden=8)
CHOICES = (
    "10 balls (the paper does not give m), the hole at the board's centre, one ball per agent, see envs_jax/hole.py",
    "the number of balls left rides as a fourth, constant channel of the 20 x 20 board (the paper gives it beside)",
    "epsilon decays x0.9995 per episode (the paper does not say per what; per step it would be 0 within an episode)",
    "one gradient step per 64 env-steps instead of 8 (16 envs x 4 steps per update): the paper's schedule would "
    "take about 10 hours per seed here",
    "the full profile is the first 1,000 episodes of the paper's 5,000, the span its claims are about (Figs. 6-7)",
    "2 seeds in the full profile (its wall times: README, hole section); the settings with the load observed are a "
    "profile of their own (full_load)",
    "V2L and V4L (not the paper's): the agent also sees its own load; without it the greedy agents do worse than "
    "random ones here",
)


def view_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """A training setting ``V<r>``: the world with a view of radius ``r``; ``V<r>L``: the same with the agent's
    own load observed."""
    load = setting.endswith("L")
    radius = setting[1:-1] if load else setting[1:]
    if setting[:1] != "V" or not radius.isdigit():
        return None
    return {"view": int(radius), **({"observe_load": True} if load else {})}


EXPERIMENT = Experiment(
    name="hole", title="Figs. 4-7 of the hole paper, per-agent DDQN in the hole world", world_name="hole",
    algos=(Algo("dqn", "per-agent DDQN", "tab:blue", emphasis=True),),
    tests=(Test("own view", {}, seed=60_000, own=True),),
    table=TableSpec(
        title="Figs. 4-7: average per-agent episode reward (greedy) by view radius, the hole world",
        test="own view", columns=(*VIEWS, *LOADED),
        paper={"dqn": {"V2": "total reward rises over the first 1000 episodes",
                       "V4": "no learning in 1000 episodes", "V2L": "not in the paper", "V4L": "not in the paper"}},
        caption="Columns: the view radius the agents train and are tested with; L: the agent also sees its own "
                "load (not the paper's observation). Paper: what its Figs. 4, 6 and 7 show (no numbers are given); "
                "the curves are the figures themselves.",
        observations=("With V = 2 the total reward grows explicitly over the first 1000 episodes and slowly after",
                      "1200; with V = 4 there is no explicit growth in 1000 episodes; conflicts per episode show",
                      "periodic spikes that the agents then learn to avoid (Fig. 5).")),
    profiles={
        "full": Profile(name="full", seeds=2, settings={"dqn": VIEWS}, eval_episodes=64, budget_s=3 * 3600,
                        tests=("own view",), gif_steps=EPISODE, learner={"dqn": FULL}),
        "full_load": Profile(name="full_load", seeds=2, settings={"dqn": LOADED}, eval_episodes=64,
                             budget_s=3 * 3600, tests=("own view",), gif_steps=EPISODE, learner={"dqn": FULL},
                             note="the full profile's budget with the agent's own load observed (not the paper's)"),
        "fast": Profile(name="fast", seeds=2, settings={"dqn": ("V2", "V2L")}, eval_episodes=64, budget_s=300,
                        tests=("own view",), world=FAST_WORLD, learner={"dqn": FAST},
                        note="3 agents and 3 balls on a 6 x 6 board, 50-step episodes, 3,200 episodes per run, Adam: "
                             "a first look, not the paper's setting"),
        "smoke": Profile(name="smoke", seeds=2, settings={"dqn": ("V2", "V4L")}, eval_episodes=2, budget_s=60,
                         tests=("own view",), world=dict(map_size=8, n_agents=3, n_max=3, n_balls=3, max_steps=20),
                         fast_compile=True, learner={"dqn": SMOKE},
                         note="a tiny world and budget that check the pipeline; its numbers mean nothing"),
    },
    setting_world=view_world, unit="view", metric="average per-agent episode reward",
    curve_metrics={"team_return": "total reward per episode", "conflicts": "conflicts per episode"},
    gif="hole.gif", choices=CHOICES, line_styles={"V4": "--", "V4L": "--"},
)
