"""Learners, one module per family (losses plus ``make_train``), and the dispatch by algorithm name.

    config = config_class("qmix")(algo="qmix", lr=1e-3); trainer = make_train(config, env)

Every trainer follows the learner protocol, :class:`~jaxmarl_lab.learners.protocol.Trainer`
(``init``, ``update``, ``train``, ``initial_carry``, ``act``, ``greedy_returns`` and its declared
:class:`~jaxmarl_lab.learners.protocol.LearnerInfo`): callers need nothing else.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

# algorithm -> (module, config class name)
_FAMILIES: dict[str, tuple[str, str]] = {
    **{a: ("jaxmarl_lab.learners.value", "ValueConfig") for a in ("dqn", "vdn", "qmix", "manager")},
    **{a: ("jaxmarl_lab.learners.ppo", "PPOConfig") for a in ("ippo", "mappo")},
    "coma": ("jaxmarl_lab.learners.coma", "COMAConfig"),
    "udan": ("jaxmarl_lab.learners.udan", "UDANConfig"),
    "poca": ("jaxmarl_lab.learners.poca", "POCAConfig"),
}


def algorithms() -> list[str]:
    """Every algorithm name the CLI accepts."""
    return list(_FAMILIES)


def family(algo: str) -> str:
    """The family (module name) of an algorithm: ``value``, ``ppo``, ``coma``, ``udan`` or ``poca``."""
    if algo not in _FAMILIES:
        raise ValueError(f"unknown algo {algo!r}; available: {', '.join(_FAMILIES)}")
    return _FAMILIES[algo][0].rsplit(".", 1)[1]


def config_class(algo: str) -> type:
    """The config dataclass of an algorithm's family."""
    family(algo)
    module, name = _FAMILIES[algo]
    return getattr(import_module(module), name)


def make_train(config: Any, env: Any) -> Any:
    """The trainer of ``config.algo`` on ``env`` (a :class:`~jaxmarl_lab.learners.protocol.Trainer`)."""
    return import_module(_FAMILIES[config.algo][0]).make_train(config, env)
