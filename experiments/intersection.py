"""Table 4 of the yield-sign intersection paper: DQN and multi-agent PPO on highway-env's intersection.

    python -m jaxmarl_lab exp run intersection                   # full: the paper's budgets, 5 seeds, 100 test episodes
    python -m jaxmarl_lab exp run intersection --profile fast    # a first look: two rows, 2 seeds
    python -m jaxmarl_lab exp run intersection --profile smoke   # CI: tiny budget, checks the pipeline
    make exp-intersection                                        # = full; FAST=1 make exp-intersection = fast

The world is ``envs_jax/intersection.py`` (highway-env 1.10.1's intersection in JAX, checked against it in
``tests/test_intersection_parity.py``). Rows of the paper's Table 4, each a training setting here:

* ``dqn`` (shared parameters): ``single-1Hz`` and ``single-5Hz`` drive one car through 10 initial IDM cars
  with spawns (probability 0.6); ``multi-1Hz`` and ``multi-5Hz`` drive four cars with no other traffic (the
  paper's multi-agent world, ``reference/paper_details.md`` item 11), every agent on the team's summed reward
  (the paper's cooperative reward is the mean: the same up to the factor 4). The hyperparameters are the
  paper's Table 1 per decision rate (``DQN_RATE``).
* ``ippo`` (shared parameters, 5 Hz, four cars, every agent on the team's mean reward): ``original``
  (destination o1, the ego's left turn),
  ``random`` (random destinations) and ``updated`` (random destinations, the updated reward: 0.1 over
  [4.5, 9] m/s, and its Table 3 learning rate and horizon), ``bigger`` (the same with its bigger networks:
  policy 64-512-512-64, value 32-256-256-32) and ``curriculum``.

The tables are the greedy policy's success rate (a test episode without any collision) and the agents
reaching their goal per episode, over the test episodes of each run's own world; the single-agent 5 Hz
model is also tested in the four-car world (the paper's "single-agent DQN 5 Hz in the 4-agent world").
``curriculum`` is PPO at 1 Hz through three stages (``setting_stages``), tested on the last stage's world.
"""

from __future__ import annotations

from jaxmarl_lab.curriculum import Stage
from jaxmarl_lab.experiment import Algo, Experiment, MetricTable, Profile, TableSpec, Test

DQN_SETTINGS = ("single-1Hz", "single-5Hz", "multi-1Hz", "multi-5Hz")
PPO_SETTINGS = ("original", "random", "updated", "bigger", "curriculum")
# Table 4: (success rate, agents at their goal per episode)
TABLE_4 = {"dqn": {"single-1Hz": (0.47, 0.47), "single-5Hz": (0.55, 0.55), "multi-1Hz": (0.11, 2.07),
                   "multi-5Hz": (0.17, 2.19)},
           "ippo": {"original": (0.62, 2.05), "random": (0.40, 2.04), "updated": (0.48, 2.93), "bigger": (0.58, 3.08),
                    "curriculum": (0.81, 3.14)}}
SINGLE_IN_FOUR = {"dqn": {"single-5Hz": (0.12, 1.85)}}
ROWS = (("success rate", "success"), ("agents at goal", "arrived"))
TRAFFIC = dict(n_agents=1, initial_vehicle_count=10, spawn_probability=0.6)  # the single-agent world (Table 2)
FOUR_CARS = dict(n_agents=4, initial_vehicle_count=0, spawn_probability=0.0)  # the multi-agent world
UPDATED_REWARD = dict(high_speed_reward=0.1, reward_speed_range=(4.5, 9.0))
# the curriculum's stages share the vehicle slots of the traffic stage (a world's state has one shape per run)
CURRICULUM_WORLD = dict(policy_frequency=1, order="shuffled", max_others=26)
# Table 1 per decision rate: gamma, one gradient step per 1 / 3 env-steps (num_envs x rollout_len / grad_steps),
# the target copied every 512 / 48 env-steps (the paper: 50), replay 15,000, batch 64, Adam 5e-4, MLP 128-128
DQN_RATE = {1: dict(gamma=0.95, num_envs=4, rollout_len=1, grad_steps=4, target_update=128),
            5: dict(gamma=0.9, num_envs=6, rollout_len=1, grad_steps=2, target_update=8)}
DQN = dict(buffer_size=15_000, batch_size=64, lr=5e-4, optimizer="adam", eps_start=1.0, eps_end=0.05,
           eps_schedule="linear", eps_steps=3_900, learning_starts=100, hidden=128, torso="mlp", mlp_layers=2,
           double_q=False, agent_id=False, total_steps=39_000)
# Table 3 (SB3-like where it is silent: no entropy bonus, no value clipping, a constant learning rate)
PPO = dict(num_envs=4, rollout_len=128, minibatches=8, epochs=10, gamma=0.99, lr=5e-4, hidden=128, torso="mlp",
           ent_coef=0.0, clip_value=False, anneal_lr=False, agent_id=False, reward_alpha=0.0, total_steps=30_720)
PPO_UPDATED = dict(lr=1e-3, rollout_len=256, minibatches=16)
PPO_BIGGER = dict(PPO_UPDATED, torso="mlp:64,512,512,64", critic_torso="mlp:32,256,256,32")
CHOICES = (
    "DQN's online update interval (1 / 3 env-steps) as gradient steps per parallel env-steps: 4 per 4 envs x 1 "
    "step at 1 Hz, 2 per 6 envs x 1 step at 5 Hz; the target period in updates (512 / 48 env-steps)",
    "DQN: epsilon 1 -> 0.05 linearly over the first 10% of the 39,000 env-steps and 100 env-steps before learning "
    "(Stable-Baselines3's defaults; the paper gives only the end points); plain DQN targets (not double)",
    "the paper's cooperative reward for every multi-agent row: PPO learns from the agents' mean reward "
    "(reward_alpha 0), DQN from their sum (team_reward; the mean up to the factor 4); the curriculum's 50/50 mix is "
    "the paper's",
    "PPO: 4 parallel envs x the paper's horizon (128; 256 updated) per update, minibatches of 64 env-steps, "
    "30,720 env-steps (the paper: 30,000), no entropy bonus, no value clipping, a constant learning rate",
    "no agent ids: one shared network reads each car's own row (absolute x, y first), as a single-agent policy "
    "driving every car would",
    "the curriculum: each stage PPO's budget (the paper gives none), the 50/50 reward mix kept in stage 3, "
    "every stage with the traffic stage's 26 other-vehicle slots",
    "tested greedy; success = no agent crashed during the episode",
)


def setting_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """The training world of a setting: one car in traffic or four alone, at 1 or 5 Hz."""
    if algo == "dqn" and setting in DQN_SETTINGS:
        hz = int(setting.split("-")[1][:-2])
        cars = TRAFFIC if setting.startswith("single") else FOUR_CARS
        return {**cars, "policy_frequency": hz, "order": "shuffled" if hz == 1 else "sorted"}
    if algo == "ippo" and setting == "curriculum":  # the stages' worlds: setting_stages
        return CURRICULUM_WORLD
    if algo == "ippo" and setting in PPO_SETTINGS:
        world = {**FOUR_CARS, "policy_frequency": 5, "destination": "o1" if setting == "original" else "random"}
        return {**world, **UPDATED_REWARD} if setting in ("updated", "bigger") else world
    return None


def setting_learner(algo: str, setting: str) -> dict:
    """The paper's hyperparameters of a setting (its Tables 1 and 3)."""
    if algo == "dqn":  # the multi-agent world's cooperative reward: the team's
        return {**DQN_RATE[int(setting.split("-")[1][:-2])], "team_reward": setting.startswith("multi")}
    return {"updated": PPO_UPDATED, "bigger": PPO_BIGGER}.get(setting, {})


def setting_stages(algo: str, setting: str, cfg) -> tuple[Stage, ...] | None:
    """The curriculum row (PPO at 1 Hz), each stage PPO's budget: one car in IDM traffic; four cars with no
    collision penalty, each on half its own and half the team's mean reward; then with the penalty."""
    if setting != "curriculum":
        return None
    mixed = {"reward_alpha": 0.5}
    return (Stage(cfg.total_steps, env=TRAFFIC),
            Stage(cfg.total_steps, env={**FOUR_CARS, "collision_reward": 0.0}, learner=mixed),
            Stage(cfg.total_steps, env=FOUR_CARS, learner=mixed))


SMOKE = dict(total_steps=96, learning_starts=16, buffer_size=64, batch_size=8, eps_steps=48, hidden=8,
             rollout_len=8, minibatches=2, epochs=1)
FAST_DQN = dict(total_steps=19_500, eps_steps=1_950)
EXPERIMENT = Experiment(
    name="intersection", title="Table 4 of the yield-sign intersection paper, DQN and multi-agent PPO",
    world_name="intersection",
    algos=(Algo("dqn", "DQN", "tab:blue"), Algo("ippo", "multi-agent PPO", "tab:red", emphasis=True)),
    tests=(Test("own world", {}, seed=40_000, own=True),
           Test("4-agent world", {**FOUR_CARS, "policy_frequency": 5, "order": "sorted"}, seed=41_000)),
    table=TableSpec(
        title="Table 4: success rate (test episodes without a collision) by model",
        test="own world", columns=DQN_SETTINGS + PPO_SETTINGS, metric="success",
        label="success rate (fraction of test episodes without a collision)",
        paper={a: {s: v[0] for s, v in t.items()} for a, t in TABLE_4.items()},
        caption="Columns: the training settings (each model is tested in its own world). Paper: Table 4's "
                "success rates as fractions.",
        observations=("Single-agent DQN succeeds about half the time; in the four-car world it and multi-agent",
                      "DQN mostly crash; multi-agent PPO does better, random destinations are harder, and the",
                      "updated reward brings more agents to their goal.")),
    metric_tables=(
        MetricTable(name="table4", title="Table 4: success rate and agents reaching their goal per episode",
                    test="own world", rows=ROWS, paper=TABLE_4,
                    caption="Success: the fraction of test episodes without any collision; agents at goal: "
                            "arrived agents per episode (of 1 or 4)."),
        MetricTable(name="four_cars", title="Table 4: the models tested in the four-car world (5 Hz)",
                    test="4-agent world", rows=ROWS, paper=SINGLE_IN_FOUR,
                    caption="Every model driving all four cars of the multi-agent world at 5 Hz; the paper "
                            "reports the single-agent DQN 5 Hz row.")),
    profiles={
        "full": Profile(name="full", seeds=5, settings={"dqn": DQN_SETTINGS, "ippo": PPO_SETTINGS},
                        eval_episodes=100, budget_s=3 * 3600, tests=("own world", "4-agent world"), gif_steps=65,
                        learner={"dqn": DQN, "ippo": PPO}),
        "fast": Profile(name="fast", seeds=2, settings={"dqn": ("single-5Hz",), "ippo": ("original",)},
                        eval_episodes=64, budget_s=300, tests=("own world",), gif_steps=65,
                        learner={"dqn": {**DQN, **FAST_DQN}, "ippo": PPO},
                        note="single-agent DQN at 5 Hz on half the paper's budget, and PPO's original row"),
        "smoke": Profile(name="smoke", seeds=2, settings={"dqn": ("multi-5Hz",), "ippo": ("original",)},
                         eval_episodes=2, budget_s=60, tests=("own world",), gif_steps=10, world={"max_steps": 8},
                         fast_compile=True, learner={"dqn": {**DQN, **SMOKE}, "ippo": {**PPO, **SMOKE}},
                         note="a tiny budget on the four-car world (no traffic: the cheapest to compile), 8-step "
                              "episodes, that checks the pipeline; its numbers mean nothing"),
    },
    setting_world=setting_world, setting_learner=setting_learner, setting_stages=setting_stages, unit="setting",
    metric="average per-agent episode reward",
    curve_metrics={"success": "training episodes without a collision", "arrived": "agents at their goal"},
    gif="intersection.gif", choices=CHOICES,
)
