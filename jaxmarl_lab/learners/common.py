"""The learner core shared by the families: the loop state every trainer carries (:class:`LoopState`), the
setup, start, rollout collection, learning-rate annealing and ``train`` written once (:class:`TrainerBase`),
the clipped, sweepable optimiser, setting its hyperparameters by name, the check of swept hyperparameters,
the global-state fallback and the finished-episode return.

A family subclasses :class:`TrainerBase` and :class:`LoopState` and writes its acting (``act`` for
:meth:`TrainerBase.collect`), what a step of a rollout keeps, and its learning step on the losses of
:mod:`jaxmarl_lab.learners.losses`."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_jax.core import Env
from envs_jax.wrappers import AutoReset, EpisodeStats
from jaxmarl_lab.learners import evaluate

__all__ = ["LoopState", "TrainerBase", "check_hp", "clipped_optimizer", "ended_episodes", "finished_return",
           "get_hyperparam", "global_state", "run_updates", "set_hyperparam"]


def clipped_optimizer(name: str, lr: float, max_grad_norm: float, *, rmsprop_decay: float,
                      rmsprop_eps: float = 1e-5) -> optax.GradientTransformation:
    """``chain(clip_by_global_norm(max_grad_norm), inject_hyperparams(adam | rmsprop | radam)(learning_rate=lr, ...))``.

    ``name`` is ``"adam"`` or ``"radam"`` (optax's defaults) or ``"rmsprop"`` (``decay=rmsprop_decay``,
    ``eps=rmsprop_eps``). The learning rate is a hyperparameter of the state, where a traced (swept) value
    can be put with :func:`set_hyperparam`.
    """
    if name == "adam":
        opt = optax.inject_hyperparams(optax.adam)(learning_rate=lr)
    elif name == "radam":
        opt = optax.inject_hyperparams(optax.radam)(learning_rate=lr)
    elif name == "rmsprop":
        opt = optax.inject_hyperparams(optax.rmsprop)(learning_rate=lr, decay=rmsprop_decay, eps=rmsprop_eps)
    else:
        raise ValueError(f"optimizer must be 'adam', 'rmsprop' or 'radam', got {name!r}")
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), opt)


def set_hyperparam(opt_state: Any, **values: Any) -> Any:
    """A copy of ``opt_state`` with the named injected hyperparameters (``optax.inject_hyperparams``) set,
    wherever they are in the optimiser chain: ``set_hyperparam(opt, learning_rate=lr)``."""
    try:
        return optax.tree_utils.tree_set(opt_state, **values)
    except KeyError:
        raise ValueError(f"the optimiser state has no hyperparameter(s) {sorted(values)} to set "
                         "(not built with optax.inject_hyperparams?)") from None


def get_hyperparam(opt_state: Any, name: str) -> Any:
    """The injected hyperparameter ``name`` of ``opt_state``, wherever it is in the optimiser chain."""
    value = optax.tree_utils.tree_get(opt_state, name)
    if value is None:
        raise ValueError(f"the optimiser state has no hyperparameter {name!r}")
    return value


def check_hp(hp: dict | None, allowed: Iterable[str]) -> None:
    """Refuse (``ValueError``) swept hyperparameters a trainer does not trace."""
    allowed = tuple(allowed)
    unknown = sorted(set(hp or {}) - set(allowed))
    if unknown:
        names = allowed[0] if len(allowed) == 1 else f"{', '.join(allowed[:-1])} and {allowed[-1]}"
        raise ValueError(f"hyperparameter(s) {unknown} cannot be swept (traced): only {names} can")


def run_updates(trainer: Any, state: Any, length: int, report: Any = None, snapshots: int = 0) -> tuple:
    """``length`` updates of one seed as one ``lax.scan``: ``(state, metrics [length])``.

    ``report(i)`` (a host callback) gets the 0-based index of every 1% of the updates once it is done;
    it reads only the (unbatched) update counter, so the numbers are those without it. With ``snapshots``
    (at most ``length``), also the parameters after every ``length // snapshots`` updates, ``[snapshots,
    ...]``, as a third output (kept in the scan's carry, so the update is compiled once).
    """
    if report is None and not snapshots:
        return jax.lax.scan(lambda s, _: trainer.update(s), state, None, length)
    every = max(1, length // 100)
    piece = length // snapshots if snapshots else 0

    def body(carry: tuple, i: jax.Array) -> tuple[tuple, dict]:
        s, kept = carry
        s, m = trainer.update(s)
        if report is not None:
            jax.lax.cond((i + 1) % every == 0, lambda: jax.debug.callback(report, i), lambda: None)
        if snapshots:
            k = jnp.clip((i + 1) // piece - 1, 0, snapshots - 1)
            take = ((i + 1) % piece == 0) & ((i + 1) // piece <= snapshots)
            kept = jax.tree.map(lambda b, p: b.at[k].set(jnp.where(take, p, b[k])), kept, s.params)
        return (s, kept), m

    kept = jax.tree.map(lambda p: jnp.zeros((snapshots, *p.shape), p.dtype), state.params) if snapshots else None
    (state, kept), metrics = jax.lax.scan(body, (state, kept), jnp.arange(length))
    return (state, metrics, kept) if snapshots else (state, metrics)


@struct.dataclass
class LoopState:
    """What every trainer carries from update to update (a family's state adds its own fields)."""

    params: Any
    opt: Any
    env_state: Any  # [E] the parallel envs (auto-resetting, with episode statistics)
    ts: Any  # [E] their current time steps
    key: jax.Array
    update: jax.Array  # updates done
    steps: jax.Array  # env-steps done (summed over the envs)
    last_return: jax.Array  # the mean return of the last rollout in which episodes ended
    hp: dict  # the traced (sweepable) hyperparameters
    hidden: Any  # [E, n, ...] the agents' acting carry (None for feed-forward learners)
    first: Any  # [E] the current observations start an episode (None where the learner does not need it)


class TrainerBase:
    """The learner core: the setup, start, rollout collection, annealing and the protocol members
    (:class:`~jaxmarl_lab.learners.protocol.Trainer`) written once. A family calls :meth:`setup` in its
    ``__init__`` and builds on :meth:`begin`, :meth:`start_state`, :meth:`collect` and :meth:`advance`."""

    config: Any
    num_updates: int
    base: Env

    def setup(self, config: Any, env: Env) -> None:
        """Bind ``config`` and the world: ``base`` (as given), ``env`` (auto-resetting with the true last
        time step in ``info["final"]`` and episode statistics), ``n`` slots, the update counts."""
        self.config = config
        self.base = env
        self.train_in(env)
        self.n = env.n_max
        self.steps_per_update = config.num_envs * config.rollout_len
        self.num_updates = max(1, config.total_steps // self.steps_per_update)
        self.update_offset = 0  # where this trainer's updates start in a longer run (a curriculum stage)

    def train_in(self, env: Env) -> None:
        """Train in ``env`` (as ``env``: auto-resetting, with the true last time step and episode statistics);
        ``base`` stays the world as given, the default of evaluation (self-play trains against itself, but is
        tested against the world's own opponent)."""
        self.env = EpisodeStats(AutoReset(env, final=True))

    def _prep(self, obs: jax.Array) -> jax.Array:
        """Observations as the networks' float input (scaled by the world's ``obs_scale``)."""
        return obs.astype(jnp.float32) * self.base.obs_scale

    def begin(self, key: jax.Array, hp: dict | None, defaults: Mapping[str, float], also: tuple[str, ...] = ()
              ) -> tuple[dict, jax.Array, jax.Array, jax.Array, Any, Any]:
        """The start of ``init``: ``(hp, k1, k2, key, env_state, ts)``.

        ``hp`` may set the names of ``defaults`` and ``also`` (others raise ``ValueError``); the returned
        ``hp`` holds every name of ``defaults`` (from the config unless given) and the given ones, as float32.
        ``k1``, ``k2`` are for the networks, ``key`` the state's; the envs are reset."""
        check_hp(hp, (*defaults, *also))
        hp = {**{k: jnp.asarray(v, jnp.float32) for k, v in defaults.items()},
              **({} if hp is None else {k: jnp.asarray(v, jnp.float32) for k, v in hp.items()})}
        k1, k2, k_env, key = jax.random.split(key, 4)
        env_state, ts = jax.vmap(self.env.reset)(jax.random.split(k_env, self.config.num_envs))
        return hp, k1, k2, key, env_state, ts

    @staticmethod
    def start_state(cls: type, **fields: Any) -> Any:
        """A fresh ``cls`` (a :class:`LoopState`) with no updates, steps or returns yet."""
        zero = jnp.zeros((), jnp.int32)
        return cls(update=zero, steps=zero, last_return=jnp.zeros((), jnp.float32), **fields)

    def env_action(self, action: Any) -> Any:
        """What the world is given for the learner's ``action`` (the identity; PPO clips Box actions)."""
        return action

    def collect(self, s: LoopState, key: jax.Array, act: Callable, keep: Callable | None = None
                ) -> tuple[LoopState, Any, jax.Array, jax.Array]:
        """A rollout of ``rollout_len`` steps of the ``num_envs`` envs from ``s``, as one scan.

        ``act(ts, key, carry, first) -> (action, carry, aux)`` acts at each step from the acting carry
        (``s.hidden``); ``keep(ts, action, aux, nxt, carry, first)`` is what the step stores (``nxt``: the
        next time step, whose ``info["final"]`` is the true last one at an episode end; ``carry``: after
        acting; ``first``: whether ``ts`` started an episode), by default :meth:`record` and the entries of
        ``aux`` (a dict or None). Returns ``(s with the envs, carry and first moved on, the kept steps
        [T, E, ...], ended)``, ``ended`` the episodes that ended in the rollout (:func:`ended_episodes`).
        """
        cfg = self.config
        if keep is None:
            keep = lambda ts, action, aux, nxt, carry, first: {**self.record(ts, action, nxt), **(aux or {})}  # noqa: E731

        def step(carry, k):
            env_state, ts, hidden, first = carry
            k_act, k_env = jax.random.split(k)
            action, hidden, aux = act(ts, k_act, hidden, first)
            env_state, nxt = jax.vmap(self.env.step)(jax.random.split(k_env, cfg.num_envs), env_state,
                                                     self.env_action(action))
            return (env_state, nxt, hidden, None if first is None else nxt.done), (
                keep(ts, action, aux, nxt, hidden, first), nxt.info["episode"])

        init = (s.env_state, s.ts, s.hidden, s.first)
        (env_state, ts, hidden, first), (kept, ep) = jax.lax.scan(step, init, jax.random.split(key, cfg.rollout_len))
        return (s.replace(env_state=env_state, ts=ts, hidden=hidden, first=first), kept,
                ended_episodes(ep, s.last_return))

    @staticmethod
    def record(ts: Any, action: Any, nxt: Any) -> dict:
        """What an on-policy step keeps of itself for :meth:`collect`: the observations, global state, action,
        action mask and active slots of ``ts``, the reward, true last time step (``final``), termination
        and episode end of ``nxt``."""
        return dict(obs=ts.obs, state=ts.state, action=action, mask=ts.action_mask, active=ts.active,
                    reward=nxt.reward, final=nxt.info["final"], terminated=nxt.terminated, done=nxt.done)

    def anneal(self, s: LoopState) -> LoopState:
        """With ``config.anneal_lr``: the learning rate set to the state's (maybe swept) ``lr`` decayed
        linearly to 0 over this trainer's updates (from ``update_offset``)."""
        if not self.config.anneal_lr:
            return s
        frac = jnp.clip(1.0 - (s.update - self.update_offset).astype(jnp.float32) / self.num_updates, 0.0, 1.0)
        return s.replace(opt=set_hyperparam(s.opt, learning_rate=s.hp["lr"] * frac))

    def advance(self, s: LoopState, ended: dict, **fields: Any) -> tuple[LoopState, dict]:
        """The end of an update: ``s`` one update and ``steps_per_update`` env-steps on, with ``fields`` set
        and the rollout's return as its last; and the metrics every learner reports: ``ended``'s (``return``,
        ``episodes``, the episodes' ``sum/...``, :func:`ended_episodes`)."""
        s = s.replace(update=s.update + 1, steps=s.steps + self.steps_per_update, last_return=ended["return"],
                      **fields)
        return s, {k: jnp.asarray(v, jnp.float32) for k, v in ended.items()}

    def train(self, key: jax.Array, hp: dict | None = None) -> tuple[Any, dict]:
        """The whole run of one seed as one scan: ``(final state, metrics [num_updates])``."""
        return run_updates(self, self.init(key, hp), self.num_updates)

    def greedy_returns(self, params: Any, key: jax.Array, episodes: int, env: Env | None = None) -> jax.Array:
        """Mean per-agent return ``[episodes]`` of greedy episodes (on ``env`` or the training world),
        see :func:`jaxmarl_lab.learners.evaluate.trainer_returns`."""
        return evaluate.trainer_returns(self, params, key, episodes, self.base if env is None else env)


def global_state(flat_obs: jax.Array, state: jax.Array | None, active: jax.Array, env: Env) -> jax.Array:
    """The centralised input ``[..., S]``: the world's global state flattened, or, for a world without one,
    the mean of the active agents' flat observations ``flat_obs [..., n, F]``."""
    if state is not None:
        ndim = len(getattr(env, "state_shape", state.shape[-1:]))
        return state.reshape(*state.shape[: state.ndim - ndim], -1).astype(jnp.float32)
    w = active[..., None].astype(jnp.float32)
    return (flat_obs * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)


STANDARD = ("done", "return", "mean_return", "length", "n_agents")  # EpisodeStats' own entries


def ended_episodes(ep: dict, last: jax.Array) -> dict:
    """What a rollout's ended episodes report, from its per-step ``info["episode"]`` ``ep`` (``[T, E, ...]``):
    ``return`` (their mean per-agent return; ``last`` when none ended), ``episodes`` (how many), and the sums
    over them of the team's return (``sum/team_return``, every agent's together) and of every scalar metric of
    the world (``sum/<name>``): a curve of ``sum / episodes`` over a window of updates is per episode."""
    done = ep["done"]
    ret, n = finished_return(done, ep["mean_return"], last)
    sums = {"team_return": ep["return"].sum(-1), **{k: v for k, v in ep.items() if k not in STANDARD}}
    return {"return": ret, "episodes": n, **{f"sum/{k}": (v * done).sum() for k, v in sums.items()}}


def finished_return(done: jax.Array, ret: jax.Array, last: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean return of the episodes that ended in a rollout, how many ended)``; ``last`` when none did.

    ``done`` and ``ret`` are the rollout's per-step, per-env ``info["episode"]`` flags and mean returns."""
    n_done = done.sum()
    return jnp.where(n_done > 0, (ret * done).sum() / jnp.maximum(n_done, 1), last), n_done
