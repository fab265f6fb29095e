"""Curricula: a run that walks through stages of world and learner settings.

    stages = [Stage(50_000, env={"n_agents": 1}),
              Stage(100_000, env={"n_agents": (1, 3), "step_penalty": 0.0}, learner={"reward_alpha": 0.5}),
              Stage(100_000, env={"n_agents": (1, 3)})]
    trainer = curriculum_trainer("goal", "ippo", stages)
    state, metrics = run(trainer, seed_keys(4), chunk=20, out_dir="runs/cl")   # checkpoint/resume as usual

In an experiment a training setting can be a curriculum (``Experiment.setting_stages``): the
intersection paper's PPO curriculum (one car in IDM traffic, then four cars without and with the
collision penalty) is ``experiments/intersection.py``'s ``curriculum`` row, built by :func:`stage_trainer`.

A :class:`CurriculumTrainer` is one trainer (the learner protocol,
:class:`~jaxmarl_lab.learners.protocol.Trainer`) whose update runs the
update of the current stage: network, optimiser state and replay buffer carry over
from stage to stage, and every env is reset with the new stage's world when a stage
begins. The stage is a function of the update counter in the state, so a run killed
inside a stage resumes inside it. All stages must share the world class, agent slots,
observation and action shapes, ``num_envs`` and ``rollout_len``. Acting and greedy evaluation
are the last stage's (its world by default).

Only the current stage's update is computed: under ``vmap`` (seeds), ``lax.switch`` on
a per-seed index would compute every branch, so each branch runs in a
``lax.while_loop`` entered only when its stage is current (:func:`lazy_switch`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax
from jaxmarl_lab.config import learner_config
from jaxmarl_lab.learners import make_train
from jaxmarl_lab.learners.common import TrainerBase
from jaxmarl_lab.learners.protocol import LearnerInfo

_ENV_FIELDS = ("env_state", "ts", "hidden", "first")


@dataclass(frozen=True)
class Stage:
    """A curriculum stage: its length in env-steps and the world/learner overrides it applies."""

    steps: int
    env: dict = field(default_factory=dict)
    learner: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"Stage.steps must be a positive integer, got {self.steps!r}")


def lazy_switch(index: jax.Array, branches: list, operand: Any, out_like: Any) -> Any:
    """``branches[index](operand)`` computing only the selected branch, even under ``vmap``.

    Each branch runs inside a ``while_loop`` whose condition is "this branch is selected
    and has not run yet"; under ``vmap`` a loop runs only if some batch element selects
    it. ``out_like`` is a zero-valued output of the right structure.
    """
    out = out_like
    for k, branch in enumerate(branches):
        def body(c, branch=branch):
            _, x, _ = c
            return jnp.asarray(False), x, branch(x)

        _, _, out = jax.lax.while_loop(lambda c: c[0], body, (index == k, operand, out))
    return out


class CurriculumTrainer(TrainerBase):
    """Runs ``trainers[k].update`` during stage ``k`` (see the module docstring)."""

    def __init__(self, trainers: list, updates: list[int], config: dict | None = None):
        if not trainers:
            raise ValueError("a curriculum needs at least one stage")
        spu = {t.steps_per_update for t in trainers}
        if len(spu) != 1:
            raise ValueError(f"every stage needs the same num_envs * rollout_len, got {sorted(spu)}")
        self.trainers = trainers
        self.steps_per_update = spu.pop()
        self.bounds = np.cumsum([0, *updates])  # stage k covers updates [bounds[k], bounds[k+1])
        for t, start in zip(trainers, self.bounds[:-1], strict=True):
            if hasattr(t, "update_offset"):  # schedules over updates (PPO's lr annealing) restart per stage
                t.update_offset = int(start)
        self.num_updates = int(self.bounds[-1])
        self.config = config or {}
        self.base = trainers[-1].base

    @property
    def info(self) -> LearnerInfo:
        """The stages' learner: recurrent, slot-dependent or reading the state if any stage is, the action
        specs every stage accepts."""
        infos = [t.info for t in self.trainers]
        return LearnerInfo(recurrent=any(i.recurrent for i in infos),
                           slot_dependent=any(i.slot_dependent for i in infos),
                           uses_state=any(i.uses_state for i in infos),
                           action_specs=frozenset.intersection(*(i.action_specs for i in infos)))

    def stage_of(self, update: jax.Array) -> jax.Array:
        """Index of the stage that update number ``update`` (0-based) belongs to."""
        return jnp.clip(jnp.searchsorted(jnp.asarray(self.bounds[1:]), update, side="right"), 0,
                        len(self.trainers) - 1)

    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> Any:
        """The first stage's state of one seed."""
        return self.trainers[0].init(key, hp, params)

    def initial_carry(self, lead: tuple[int, ...]) -> Any:
        """The last stage's acting carry."""
        return self.trainers[-1].initial_carry(lead)

    def act(self, params: Any, ts: Any, key: jax.Array, carry: Any = None, first: jax.Array | None = None, *,
            greedy: bool = False) -> tuple[Any, Any]:
        """The last stage's acting."""
        return self.trainers[-1].act(params, ts, key, carry, first, greedy=greedy)

    def _enter(self, k: int, s: Any) -> Any:
        """Fresh envs of stage ``k``'s world, keeping everything the learner has."""
        key, sub = jax.random.split(s.key)
        fresh = self.trainers[k].init(sub, s.hp, params=s.params)
        return s.replace(key=key, **{f: getattr(fresh, f) for f in _ENV_FIELDS if hasattr(s, f)})

    def update(self, s: Any) -> tuple[Any, dict]:
        """The current stage's update (entering the stage's world at its first update)."""
        k = self.stage_of(s.update)
        starts = jnp.asarray(self.bounds[:-1])

        def branch(i):
            def run(state):
                if i > 0:
                    state = jax.lax.cond(state.update == starts[i], lambda x: self._enter(i, x), lambda x: x, state)
                new, metrics = self.trainers[i].update(state)
                return new, {**metrics, "stage": jnp.asarray(i, jnp.float32)}
            return run

        like = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(branch(0), s))
        return lazy_switch(k, [branch(i) for i in range(len(self.trainers))], s, like)


def stage_trainer(cfg: Any, stages: Sequence[Stage], world: Callable[[dict], Any],
                  meta: dict | None = None) -> CurriculumTrainer:
    """A curriculum over ``stages`` from the learner config ``cfg`` (each stage's options and length over it)
    and ``world(overrides)``, the world of each stage's overrides."""
    trainers, updates = [], []
    for st in stages:
        t = make_train(dataclasses.replace(cfg, **{**st.learner, "total_steps": st.steps}), world(st.env))
        trainers.append(t)
        updates.append(t.num_updates)
    shapes = {(t.base.n_max, tuple(t.base.obs_shape), t.base.num_actions) for t in trainers}
    if len(shapes) != 1:
        raise ValueError(f"stages must share agent slots, observation and action shapes; got {sorted(shapes)}")
    return CurriculumTrainer(trainers, updates, {**(meta or {}), "stages": [vars(s) for s in stages]})


def curriculum_trainer(env_name: str, algo: str, stages: list[Stage], env: dict | None = None,
                       learner: dict | None = None) -> CurriculumTrainer:
    """A curriculum over ``stages`` of ``env_name`` for ``algo``, from the world's learner preset."""
    cfg = learner_config(env_name, algo, learner or {})
    return stage_trainer(cfg, stages, lambda e: envs_jax.make(env_name, **{**(env or {}), **e}),
                         {"env": env_name, "algo": algo})
