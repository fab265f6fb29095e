"""Table 2 of the takeout paper: a centralised manager DQN against decentralised DDQNs, view V = 6, 7, 9.

    python -m jaxmarl_lab exp run takeout                    # full: 6,000 episodes of 720 steps per run, 3 seeds
    python -m jaxmarl_lab exp run takeout --profile fast     # a first look on a 10 x 10 board
    python -m jaxmarl_lab exp run takeout --profile smoke    # CI: tiny budget, checks the pipeline
    make exp-takeout                                         # = full; FAST=1 make exp-takeout = fast

Twelve delivery agents on the takeout platform (``envs_jax/takeout.py``) learn where to wait for
orders and how to find their customers. The manager (``algo="manager"``) is one network over every
agent's view, trained on the summed reward with the sum of the agents' Q-values (the paper's eqs.
11-12); the decentralised agents each have their own Double DQN (``share_params=False``) on their
own reward. Both use the preset ``PRESETS["takeout"]`` and the same budget. The tables are the
greedy policy's order completion rate on test episodes of each run's own view: the average
(Table 2's last row, the mean of the restaurants' rates) and per restaurant (Table 2). The curves
are, while training: the total reward per episode (Fig. 4, ``curves_team_return.png``), the orders
completed (``curves_completion.png``), the steps from an order's arrival to its delivery (Fig. 5,
``curves_order_steps_per_delivered.png``) and the loss (Fig. 3, ``curves_train_loss.png``).
"""

from __future__ import annotations

from jaxmarl_lab.experiment import Algo, Experiment, MetricTable, Profile, TableSpec, Test

VIEWS = ("V6", "V7", "V9")
EPISODE = 720  # steps
# Table 2: completion rate (%) per restaurant 1-10, then the average
TABLE_2 = {
    "manager": {"V6": (48.16, 98.49, 97.69, 72.83, 98.56, 85.54, 97.89, 93.47, 97.47, 97.76, 88.79),
                "V7": (73.52, 98.12, 97.80, 89.69, 98.62, 95.78, 95.48, 98.48, 95.91, 99.49, 94.29),
                "V9": (86.38, 98.99, 100.00, 97.61, 97.23, 99.38, 97.33, 95.83, 97.27, 98.23, 96.82)},
    "dqn": {"V6": (11.81, 75.30, 69.39, 22.78, 78.17, 38.50, 73.14, 78.46, 47.54, 61.30, 55.64),
            "V7": (37.91, 95.48, 98.24, 65.82, 96.70, 86.78, 96.62, 95.90, 88.07, 96.36, 85.79),
            "V9": (54.60, 96.56, 99.26, 76.95, 97.10, 95.63, 98.70, 98.82, 96.01, 97.12, 91.08)},
}
ROWS = (*((f"restaurant {k}", f"completion_r{k}") for k in range(1, 11)), ("average", "completion_mean"))
DECENTRALISED = dict(share_params=False)
# the paper's budget: 6,000 episodes of 720 steps (its Fig. 4 axis)
FULL = dict(total_steps=6_000 * EPISODE)
# the fast profile: 4 agents and 48 orders on a 10 x 10 board (the 10 restaurants' layout scaled), 120-step episodes
FAST_WORLD = dict(map_size=12, n_agents=4, n_max=4, n_orders=48, max_steps=120)
FAST = dict(total_steps=192_000, eps_steps=120_000, eps_schedule="linear", grad_steps=2)
SMOKE = dict(total_steps=640, num_envs=4, rollout_len=8, grad_steps=1, batch_size=8, buffer_size=256,
             learning_starts=64, eps_steps=320, hidden=8)
CHOICES = (
    "the restaurants' cells, the order arrivals (uniform over restaurants and the first 672 steps) and the "
    "contract rule (the nearest free agent in the 5 x 5 area, one contract per restaurant per step): "
    "envs_jax/takeout.py",
    "the observation: the (2V+1)^2 window with agents, restaurants, waiting orders and the agent's customer, "
    "plus the distance to its target and its phase as constant planes (the paper's Input2 as planes)",
    "epsilon decays exponentially from 1 to 0.1 over 1.75M env-steps (0.15 at 2,000 episodes, the paper's "
    "Sec. 5.4); the paper's phi = 0.9999995 per step contradicts that (reference/paper_details.md item 9)",
    "replay 5,000, batch 64, Adam 5e-4 and one gradient step per 128 env-steps (the paper does not give them)",
    "an MLP torso (128 units), not the paper's CNN (its Fig. 2: conv, max-pool, dense): on the fast profile a CNN "
    "(cnn:16x3s2,32x3) learned as well at a quarter of the speed on 2 cores; --set torso=cnn:16x3s2,32x3 for it",
    "tested greedy (the paper tests with epsilon 0.1)",
)


def view_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """A training setting ``V<r>``: the world with a view of radius ``r``."""
    if setting[:1] != "V" or not setting[1:].isdigit():
        return None
    return {"view": int(setting[1:])}


def _learners(extra: dict) -> dict:
    return {"manager": dict(extra), "dqn": {**DECENTRALISED, **extra}}


EXPERIMENT = Experiment(
    name="takeout", title="Table 2 of the takeout paper, centralised manager DQN against decentralised DDQNs",
    world_name="takeout",
    algos=(Algo("manager", "centralised manager DQN", "tab:red", emphasis=True),
           Algo("dqn", "decentralised DDQNs", "tab:blue")),
    tests=(Test("own view", {}, seed=70_000, own=True),),
    table=TableSpec(
        title="Table 2: average order completion rate (%) by view radius, the takeout platform",
        test="own view", columns=VIEWS, metric="completion_mean",
        label="order completion rate (%, the mean of the restaurants' rates)",
        paper={a: {v: rows[-1] for v, rows in t.items()} for a, t in TABLE_2.items()},
        caption="Columns: the view radius V the agents train and are tested with (a (2V+1)^2 window). Paper: "
                "Table 2's average row (3 runs, tested with epsilon 0.1).",
        observations=("The centralised DQN completes more orders than the decentralised DQNs at every view; both",
                      "improve with the view; decentralised agents crowd a few restaurants (Fig. 6) and",
                      "restaurants 1 and 4, near corners, are served least.")),
    metric_tables=(MetricTable(
        name="restaurants", title="Table 2: order completion rate (%) per restaurant", test="own view", rows=ROWS,
        paper=TABLE_2,
        caption="The % of each restaurant's orders of a test episode delivered by its end, averaged over the "
                "episodes; average: the mean of the restaurants' rates."),),
    profiles={
        "full": Profile(name="full", seeds=3, settings={"manager": VIEWS, "dqn": VIEWS}, eval_episodes=16,
                        budget_s=48 * 3600, tests=("own view",), gif_steps=EPISODE, learner=_learners(FULL)),
        "fast": Profile(name="fast", seeds=2, settings={"manager": ("V6",), "dqn": ("V6",)}, eval_episodes=64,
                        budget_s=300, tests=("own view",), world=FAST_WORLD, learner=_learners(FAST),
                        note="4 agents, 10 restaurants and 48 orders on a 10 x 10 board, 120-step episodes, 1,600 "
                             "episodes per run: a first look, not the paper's setting"),
        "smoke": Profile(name="smoke", seeds=2, settings={"manager": ("V6",), "dqn": ("V7",)}, eval_episodes=2,
                         budget_s=60, tests=("own view",),
                         world=dict(map_size=10, n_agents=3, n_max=3, n_orders=12, max_steps=20),
                         fast_compile=True, learner=_learners(SMOKE),
                         note="a tiny world and budget that check the pipeline; its numbers mean nothing"),
    },
    setting_world=view_world, unit="view", metric="average per-agent episode reward",
    curve_metrics={"team_return": "total reward per episode", "completion": "orders completed (%)",
                   "order_steps/delivered": "steps from an order's arrival to its delivery",
                   "train/loss": "training loss"},
    maps={"locations": "Fig. 6: agents per cell"}, gif="takeout.gif", choices=CHOICES,
    line_styles={"V7": "--", "V9": ":"},
)
