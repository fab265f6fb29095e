"""The learner protocol: what every trainer gives its callers (runner, sweeps, evaluation, CLI, experiments).

    trainer = make_train(config, env)             # isinstance(trainer, Trainer)
    state, metrics = jax.jit(trainer.train)(key)   # or init + update in the runner's jitted chunks
    actions, carry = trainer.act(state.params, ts, key, trainer.initial_carry(ts.active.shape), greedy=True)
    trainer.info.recurrent, trainer.info.slot_dependent   # declared from the config, nothing to probe

Time steps given to ``act`` are batched, ``[B, n, ...]``; ``carry`` is the learner's acting state (recurrent
agents' hidden state, GCTDE-UDAN's groups) of the same batch, ``None`` for feed-forward learners, and
``first [B]`` says which observations start an episode (where a recurrent learner resets).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import jax

from envs_jax.core import ActionSpec, Box, Discrete, Env

__all__ = ["ACTION_KINDS", "LearnerInfo", "Trainer", "spec_kind"]

ACTION_KINDS = frozenset({"discrete", "box", "mixed"})


def spec_kind(spec: ActionSpec) -> str:
    """The kind of a world's action spec: ``"discrete"``, ``"box"`` or ``"mixed"`` (a dict of leaves)."""
    if isinstance(spec, Discrete):
        return "discrete"
    if isinstance(spec, Box):
        return "box"
    if isinstance(spec, Mapping):
        return "mixed"
    raise TypeError(f"not an action spec: {spec!r}")


@dataclass(frozen=True)
class LearnerInfo:
    """What a trainer is, declared from its config (and the world it is bound to).

    * ``recurrent``: its agents carry a state from step to step (``initial_carry`` is not None);
    * ``slot_dependent``: its parameter shapes depend on the world's number of slots ``env.n_max`` (one-hot
      agent ids, per-agent parameters, a mixer or critic sized by ``n``, or an input of a global state whose
      size scales with the slots), so its parameters only fit worlds with the same ``n_max``;
    * ``uses_state``: it reads the world's global state ``TimeStep.state`` where the world has one (the masked
      mean of the active agents' observations otherwise);
    * ``action_specs``: the action-spec kinds it accepts, a subset of :data:`ACTION_KINDS`.
    """

    recurrent: bool
    slot_dependent: bool
    uses_state: bool
    action_specs: frozenset[str]

    def __post_init__(self) -> None:
        if not self.action_specs or not self.action_specs <= ACTION_KINDS:
            raise ValueError(f"action_specs must be a non-empty subset of {sorted(ACTION_KINDS)}, "
                             f"got {self.action_specs!r}")

    def accepts(self, spec: ActionSpec) -> bool:
        """Whether a world with action spec ``spec`` can be learned."""
        return spec_kind(spec) in self.action_specs


@runtime_checkable
class Trainer(Protocol):
    """A learner bound to one world: pure, jittable ``init``/``update``/``train``, acting and evaluation."""

    config: Any
    """The learner's config (a frozen dataclass; a curriculum's is its description)."""
    num_updates: int
    """Updates of a full run."""
    steps_per_update: int
    """Env-steps (summed over the parallel envs) per update."""
    info: LearnerInfo
    """What the learner is, declared from its config."""

    def init(self, key: jax.Array, hp: dict | None = None, params: Any = None) -> Any:
        """The whole state of one seed (``.params`` holds the weights); ``hp`` gives traced (sweepable)
        hyperparameters, unknown names raise ``ValueError``; ``params`` continues from given weights."""
        ...

    def update(self, state: Any) -> tuple[Any, dict[str, jax.Array]]:
        """One update: ``(new state, {name: float32 scalar})``. Every learner reports ``return`` (the mean
        per-agent return of the episodes that ended in it, the last one's where none did), ``episodes`` (how
        many ended) and ``sum/team_return`` and ``sum/<metric>`` (their sums of the team's return and of every
        scalar metric of the world), beside its own (losses, epsilon, ...)."""
        ...

    def train(self, key: jax.Array, hp: dict | None = None) -> tuple[Any, dict[str, jax.Array]]:
        """The whole run of one seed as one ``lax.scan`` of ``update``: ``(final state, metrics [num_updates])``."""
        ...

    def initial_carry(self, lead: tuple[int, ...]) -> Any:
        """The acting state at an episode start for ``lead = (*batch, n_slots)``; None for feed-forward learners."""
        ...

    def act(self, params: Any, ts: Any, key: jax.Array, carry: Any = None, first: jax.Array | None = None, *,
            greedy: bool = False) -> tuple[Any, Any]:
        """Actions for a batched time step ``ts [B, n, ...]`` and the new carry (None stays None).

        ``carry`` None means :meth:`initial_carry`; ``first [B]`` (default all True) marks observations that
        start an episode. ``greedy``: value learners take the best legal action, policy learners the mode;
        otherwise value learners explore with ``config.eps_end`` and policy learners sample."""
        ...

    def greedy_returns(self, params: Any, key: jax.Array, episodes: int, env: Env | None = None) -> jax.Array:
        """Mean per-agent return ``[episodes]`` of greedy episodes on ``env`` (default: the training world)."""
        ...
