"""Typed configs, per-paper presets and ``key=value`` overrides from the command line.

    cfg = learner_config("pursuit", "qmix", {"lr": 1e-3})   # the world's preset, then overrides
"""

from __future__ import annotations

import ast
import dataclasses
from typing import Any

from jaxmarl_lab.learners import config_class, family

# Learner settings per world and family (the papers' where they state them, scaled to 2 CPU cores; the
# measurements behind the pursuit choices are in the README's Table II section).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # GCTDE-UDAN, Cooperative Pursuit: 300-step episodes, ~1400 episodes per run (SPEC section 1). MLP torso
    # (the CNN torso is ~10x slower on 2 CPU cores; torso=cnn to use it); four gradient steps on 64 transitions
    # per update of 8 envs x 30 steps.
    "pursuit": {
        "value": dict(num_envs=8, rollout_len=30, total_steps=420_000, buffer_size=20_000, batch_size=64,
                      grad_steps=4, learning_starts=5_000, eps_steps=150_000, target_update=67, lr=5e-4,
                      torso="mlp"),
        "ppo": dict(num_envs=16, rollout_len=30, total_steps=420_000, epochs=4, minibatches=4, lr=5e-4,
                    torso="mlp"),
        "coma": dict(num_envs=16, rollout_len=30, total_steps=420_000, torso="mlp"),
        # the value schedule with 8 stored 30-step sequences per gradient step; groups of 4 (the paper's),
        # attention within 5 cells (the wolves' view radius)
        "udan": dict(num_envs=8, rollout_len=30, total_steps=420_000, buffer_size=20_000, batch_size=8,
                     grad_steps=4, learning_starts=5_000, eps_steps=150_000, target_update=67, lr=5e-4,
                     torso="mlp", group_size=4, attn_radius=5),
    },
    "signal": {
        "value": dict(num_envs=32, rollout_len=1, total_steps=12_000, buffer_size=4_000, batch_size=64,
                      learning_starts=512, eps_steps=6_000, target_update=20, lr=2e-3, gamma=0.0, torso="mlp",
                      hidden=16),
        "udan": dict(num_envs=32, rollout_len=1, total_steps=12_000, buffer_size=4_000, batch_size=64,
                     learning_starts=512, eps_steps=6_000, target_update=20, lr=2e-3, gamma=0.0, torso="mlp",
                     hidden=16, code=8, max_groups=2),
    },
    "matrix": {
        "value": dict(num_envs=32, rollout_len=1, total_steps=20_000, buffer_size=2_000, batch_size=64,
                      learning_starts=256, eps_steps=10_000, target_update=20, lr=1e-3, gamma=0.0, torso="mlp"),
        "ppo": dict(num_envs=32, rollout_len=4, total_steps=20_000, gamma=0.0, lr=3e-3, torso="mlp"),
    },
    "two_step": {
        "value": dict(num_envs=32, rollout_len=2, total_steps=40_000, buffer_size=4_000, batch_size=64,
                      learning_starts=512, eps_steps=20_000, target_update=20, lr=1e-3, gamma=1.0, torso="mlp"),
        "ppo": dict(num_envs=32, rollout_len=8, total_steps=30_000, gamma=1.0, lr=3e-3, torso="mlp"),
        "poca": dict(num_envs=32, rollout_len=8, total_steps=30_000, gamma=1.0, lr=3e-3, torso="mlp", hidden=32,
                     embed=32),
        "coma": dict(num_envs=32, rollout_len=2, total_steps=20_000, gamma=1.0, lr=2e-3, critic_lr=1e-2,
                     optimizer="adam", critic_steps=2, target_update=5, ent_coef=0.01, eps_start=0.5, eps_end=0.01,
                     eps_steps=10_000, hidden=32, critic_hidden=64, torso="mlp"),
    },
    "goal": {
        "value": dict(num_envs=16, rollout_len=4, total_steps=60_000, buffer_size=10_000, batch_size=64,
                      learning_starts=1_000, eps_steps=30_000, target_update=50, lr=1e-3, gamma=0.95, torso="mlp"),
        "ppo": dict(num_envs=32, rollout_len=16, total_steps=150_000, gamma=0.95, lr=3e-3, torso="mlp"),
        "coma": dict(num_envs=16, rollout_len=16, total_steps=80_000, gamma=0.95, lr=1e-3, critic_lr=5e-3,
                     optimizer="adam", critic_steps=2, target_update=5, ent_coef=0.01, hidden=64, critic_hidden=64,
                     torso="mlp"),
    },
    "reach": {
        "ppo": dict(num_envs=64, rollout_len=20, total_steps=60_000, epochs=8, lr=5e-3, gamma=0.9, ent_coef=0.0,
                    log_std_init=-0.5, torso="mlp"),
    },
    # the swarm paper's MA-POCA (its Table 5: 3 epochs, gamma 0.99, entropy 0.005; batch 1024 of a 20480 buffer, lr
    # 1e-4, 3 x 512 units), scaled to 2 CPU cores: 32 envs x 64 steps (a 2048-step buffer) in 4 minibatches of 512,
    # lr 3e-4 (ml-agents' example), 128 units; no agent ids (ml-agents has none: a tank knows its place from its
    # observation)
    "swarm": {
        "poca": dict(num_envs=32, rollout_len=64, epochs=3, minibatches=4, lr=3e-4, ent_coef=0.005, gamma=0.99,
                     gae_lambda=0.95, hidden=128, embed=64, torso="mlp", agent_id=False),
    },
}

# the paper's other MAgent-style worlds (Fig. 5(b), 5(c)) start from pursuit's settings: MLP torsos, the same
# update schedule; their experiments set the budgets
PRESETS["queue"] = PRESETS["tiger"] = PRESETS["pursuit"]
# the physical experiments (Surrounded, Find-water): the same, with GCTDE-UDAN's attention within the agents' view (3)
PRESETS["surround"] = PRESETS["find_water"] = {**PRESETS["pursuit"],
                                                "udan": dict(PRESETS["pursuit"]["udan"], attn_radius=3)}

# the hole paper's DDQN (its Tables 2-3): its CNN, RMSprop 2e-4, replay 2000, batch 128, gamma 0.95; one gradient
# step per 8 env-steps (16 envs x 4 steps, 8 gradient steps per update), the target copied every 128 env-steps
# (the paper's 100, rounded to whole updates), epsilon x0.9995 per episode from 1 (0.05 after ~6000 episodes).
# Per-agent networks (share_params=False) are the experiment's: the option is DQN's only.
PRESETS["hole"] = {"value": dict(num_envs=16, rollout_len=4, grad_steps=8, buffer_size=2_000, batch_size=128,
                                 learning_starts=1_000, gamma=0.95, lr=2e-4, optimizer="rmsprop", target_update=2,
                                 eps_start=1.0, eps_end=0.05, eps_schedule="exponential", eps_steps=2_995_000,
                                 torso="cnn:16x2s2,32x2,32x2", hidden=128, double_q=True)}

# the takeout paper's DQNs (its Table 1; replay, batch, optimiser and network sizes it does not give): gamma 0.95, the
# target copied every 7,200 env-steps (56 updates of 16 envs x 8 steps), epsilon exponential from 1 to 0.1 over
# 1.75M env-steps (0.15 at 2,000 episodes of 720 steps, as its Sec. 5.4 says; its phi = 0.9999995 per step would give
# 0.49 there); Adam 5e-4, replay 5,000, batch 64. An MLP torso, not the paper's CNN (Fig. 2): on the fast profile the
# CNN "cnn:16x3s2,32x3" learned as well (README, takeout section) at a quarter of the MLP's speed on 2 cores
PRESETS["takeout"] = {"value": dict(num_envs=16, rollout_len=8, grad_steps=1, buffer_size=5_000, batch_size=64,
                                    learning_starts=1_024, gamma=0.95, lr=5e-4, optimizer="adam", target_update=56,
                                    eps_start=1.0, eps_end=0.1, eps_schedule="exponential", eps_steps=1_750_000,
                                    torso="mlp", hidden=128, double_q=True)}

_CONSTANTS = {"true": True, "false": False, "none": None}


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["lr=5e-4", "torso=cnn"]`` -> ``{"lr": 0.0005, "torso": "cnn"}`` (Python literals, else strings;
    ``true``/``false``/``none`` in any case are the Python constants)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        k, v = item.split("=", 1)
        if v.strip().lower() in _CONSTANTS:
            out[k.strip()] = _CONSTANTS[v.strip().lower()]
            continue
        try:
            out[k.strip()] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k.strip()] = v
    return out


def learner_config(env_name: str, algo: str, overrides: dict[str, Any] | None = None) -> Any:
    """The preset of ``env_name`` for ``algo``'s family with ``overrides``; unknown keys raise ``ValueError``."""
    cls = config_class(algo)
    known = {f.name for f in dataclasses.fields(cls)}
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - known)
    if bad:
        raise ValueError(f"unknown learner option(s) {', '.join(bad)} for {algo}; known: {', '.join(sorted(known))}")
    preset = {k: v for k, v in PRESETS.get(env_name, {}).get(family(algo), {}).items() if k in known}
    return cls(**{**preset, **overrides, "algo": algo})
