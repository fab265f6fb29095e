"""Figs. 4-5 of the swarm-fighting paper: MA-POCA (MARL) against MA-POCA with behaviour cloning (MARL-BC), 3 v 3.

    python -m jaxmarl_lab exp run swarm                   # full: 2.5M env-steps x 4 seeds per method
    python -m jaxmarl_lab exp run swarm --profile fast    # a first look in minutes
    python -m jaxmarl_lab exp run swarm --profile smoke   # CI: tiny budget, checks the pipeline
    make exp-swarm                                        # = full; FAST=1 make exp-swarm = fast

Three red tanks (``envs_jax/swarm.py``) learn to fight three green ones. The profiles' settings train against the
scripted ``charge`` policy, a fixed reference opponent (turn to the nearest enemy in sight, hold at shell range,
fire when aimed); the ``-SP`` settings (``--train MARL-SP,MARL-BC-SP``) train by self-play, the paper's way,
against a pool of their own past policies (``PPOConfig.self_play``, ml-agents' defaults), and are tested against
the same reference. Every method is MA-POCA (``jaxmarl_lab/learners/poca.py``, the preset ``PRESETS["swarm"]``)
with the same budget and seeds; ``MARL-BC`` adds ml-agents' behaviour cloning (a separate Adam step of the actor
after every update, strength 0.5 for the whole run, as the paper's "first 100M steps" of its 100M) on the
demonstrations in ``experiments/published/swarm/demos.npz``: the scripted reference itself driving the red team
(``demos.json`` says how they were made and how well the demonstrator fights; the README's swarm section why it is
not a trained MA-POCA model, as the paper's was), so ``make exp-swarm`` needs no expert of its own. The group
reward (the paper's Table 4) reaches MA-POCA through ``info["group_reward"]`` (``group_in_reward=False``); the
agents' rewards are its Table 3.

The table is the greedy policy's win rate against the reference after training (its reward against random tanks
in the table of every test). Fig. 4 is ``checkpoints.png``: snapshots of every seed through training play the
reference, and MARL-BC's snapshots play MARL's of the same seed and checkpoint with the sides swapped (the
paper's "two identical matches with sides swapped"), greedy both. The curves are, per training episode, the win
rate in training fights, the team's summed agent reward and its group reward (Fig. 5). The paper's three phases
are judged from these.
"""

from __future__ import annotations

from jaxmarl_lab.experiment import Algo, Checkpoints, Experiment, MetricTable, Profile, TableSpec, Test

SETTINGS = ("MARL", "MARL-BC")  # trained against the reference (every profile)
SELF_PLAY_SETTINGS = ("MARL-SP", "MARL-BC-SP")  # trained by self-play, the paper's way (--train MARL-SP,MARL-BC-SP)
# recorded by: python -m jaxmarl_lab demos --env swarm --scripted charge --env-set opponent=charge
#   --env-set group_in_reward=false --env-set max_steps=600 --steps 12800 --envs 32 --out <this file> (demos.json)
DEMOS = "experiments/published/swarm/demos.npz"
# ml-agents' BC step: 3 epochs over the demonstration buffer (samples_per_update 0: all of it) in batches of the
# trainer's; here 3 epochs of 4 batches of 512 demonstration steps (1,536 tank-steps each): about half the buffer
BC = dict(bc_demos=DEMOS, bc_strength=0.5, bc_steps=0, bc_epochs=3, bc_minibatches=4, bc_batch=512)
# self-play as ml-agents' defaults (window 10, save_steps 20000, swap_steps 2000, half the games against the
# current policy); the opponents of each env drawn per swap (ml-agents: one for all)
SELF_PLAY = dict(self_play=10, self_play_save=20_000, self_play_swap=2_000, self_play_latest=0.5)
# every profile's world: the group reward apart for MA-POCA's group value, 60-second fights (the paper's 8000 frames
# are 160 s); the profiles' settings train against the scripted reference opponent
WORLD = dict(group_in_reward=False, max_steps=600)
REFERENCE = dict(opponent="charge")
PAPER_MARL = "slow start, behind MARL-BC from 5M to 50M steps, ahead (52.7%) at 100M"
PAPER_BC = "ahead from 5M steps, 87.4% at 20M, then caught up"
ROWS = (("win", "win"), ("loss", "loss"), ("tie", "tie"), ("enemy tanks hit", "hits"), ("enemy tanks killed", "kills"),
        ("hp taken from own tanks", "friendly_damage"), ("group reward", "group_reward"))
CHOICES = (
    "the training opponent: the world's scripted 'charge' policy, a fixed reference (2 cores do not give self-play "
    "the budget to learn: the -SP settings train the paper's way); the tests play the reference, and MARL-BC's "
    "snapshots play MARL's head to head with the sides swapped",
    "the demonstrator: the scripted reference policy driving the red team (demos.json), not a trained MA-POCA "
    "model (the paper's: 100M self-play steps and a curriculum of ever stronger opponents; ours had not learned to "
    "win: README, swarm section)",
    "BC at strength 0.5 for the whole run (the paper's: the first 100M of 100M steps), ml-agents' separate BC step "
    "(3 epochs of 4 minibatches of 512 demonstration steps after every update, about half the demonstrations)",
    "60-second fights (600 steps of 0.1 s; the paper's 8000 Unity frames, 160 s) on 2 CPU cores",
)


def setting_world(algo: str, setting: str, slot_dependent: bool) -> dict | None:
    """Every setting's world is the profile's with the reference opponent (self-play replaces it in training)."""
    return dict(REFERENCE) if setting in SETTINGS + SELF_PLAY_SETTINGS else None


def setting_learner(algo: str, setting: str) -> dict:
    """``-BC`` adds behaviour cloning from the committed demonstrations, ``-SP`` self-play against past selves."""
    return {**(BC if setting.startswith("MARL-BC") else {}), **(SELF_PLAY if setting.endswith("-SP") else {})}


FULL = dict(total_steps=2_500_000)
FAST = dict(total_steps=150_000)
SMOKE = dict(total_steps=512, num_envs=4, rollout_len=16, minibatches=2, epochs=1, hidden=16, embed=8, heads=2,
             bc_epochs=1, bc_minibatches=1, bc_batch=8)

EXPERIMENT = Experiment(
    name="swarm", title="Figs. 4-5 of the swarm-fighting paper, MA-POCA with and without behaviour cloning",
    world_name="swarm",
    algos=(Algo("poca", "MA-POCA", "tab:pink", emphasis=True),),
    tests=(Test("charge", REFERENCE, seed=90_000), Test("random", {"opponent": "random"}, seed=90_001)),
    table=TableSpec(
        title="Win rate of the greedy red team against the scripted reference (charge), 3 v 3",
        test="charge", columns=SETTINGS + SELF_PLAY_SETTINGS, metric="win", label="win rate (wins per test episode)",
        paper={"poca": {**dict.fromkeys(("MARL", "MARL-SP"), PAPER_MARL),
                        **dict.fromkeys(("MARL-BC", "MARL-BC-SP"), PAPER_BC)}},
        caption="Columns: MA-POCA alone (MARL) and with behaviour cloning (MARL-BC), the same budget and seeds, "
                "trained against the reference or (-SP) by self-play against past selves (empty where not run). "
                "Paper: Fig. 4, the two methods' models against each other (self-play training), in words.",
        observations=("Three phases: both learn slowly at first; MARL-BC then leads; MARL catches up and passes",
                      "it as the demonstrations stop fitting the stronger opponents.")),
    metric_tables=(MetricTable(name="outcomes", title="The greedy red team against the reference, per episode",
                               test="charge", rows=ROWS,
                               caption="Means over the test episodes of each seed's model; hits count damaged "
                                       "enemy tanks per shooter and step."),),
    profiles={
        # 4 seeds: 2 per host device (3 would not divide over the 2 devices and run on one)
        "full": Profile(name="full", seeds=4, settings={"poca": SETTINGS}, eval_episodes=200, budget_s=3600,
                        tests=("charge", "random"), gif_steps=600, world=WORLD, learner={"poca": FULL},
                        checkpoints=10),
        "fast": Profile(name="fast", seeds=2, settings={"poca": SETTINGS}, eval_episodes=32, budget_s=300,
                        tests=("charge",), gif_steps=300, world=WORLD, learner={"poca": FAST}, checkpoints=3,
                        note="150K env-steps per seed: the start of the curves, not the paper's budget"),
        "smoke": Profile(name="smoke", seeds=2, settings={"poca": SETTINGS}, eval_episodes=2, budget_s=60,
                         tests=("charge",), gif_steps=10, world=dict(WORLD, max_steps=20), fast_compile=True,
                         checkpoints=2, learner={"poca": SMOKE},
                         note="a tiny budget that checks the pipeline; its numbers mean nothing"),
    },
    setting_world=setting_world, setting_learner=setting_learner, unit="method",
    metric="average per-tank episode reward",
    curve_metrics={"win": "win rate in training fights (against the reference, or past selves for -SP)",
                   "team_return": "the team's summed agent reward per episode",
                   "group_reward": "group reward per episode", "train/bc_loss": "BC loss"},
    gif="swarm.gif", choices=CHOICES, line_styles={"MARL": "-", "MARL-BC": "--"},
    # Fig. 4: snapshots through training against the reference, and MARL-BC's against MARL's with the sides swapped
    checkpoints=Checkpoints(test="charge", head_to_head=(("MARL-BC", "MARL"), ("MARL-BC-SP", "MARL-SP")),
                            sides=({}, {"learner_team": "green"}), episodes=32, metrics=("loss", "tie")),
)
