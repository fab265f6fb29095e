"""The declared experiments: every module of the repository's ``experiments/`` folder with an ``EXPERIMENT``.

    experiments()          # {name: Experiment}
    get("pursuit")         # one of them
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

from jaxmarl_lab.experiment.spec import Experiment

__all__ = ["experiments", "get", "module_of"]

ROOT = Path(__file__).resolve().parents[2]  # the repository (experiments/ lives beside the packages)


def _modules() -> list[str]:
    folder = ROOT / "experiments"
    return sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_")) if folder.is_dir() else []


def experiments() -> dict[str, Experiment]:
    """Every declared experiment by name (importing ``experiments.<module>`` for each module)."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    out: dict[str, Experiment] = {}
    for stem in _modules():
        exp = getattr(importlib.import_module(f"experiments.{stem}"), "EXPERIMENT", None)
        if isinstance(exp, Experiment):
            if exp.name in out:
                raise ValueError(f"experiment name {exp.name!r} is declared twice (experiments/{stem}.py)")
            out[exp.name] = exp
            _MODULES[exp.name] = stem
    return out


_MODULES: dict[str, str] = {}


def module_of(name: str) -> str:
    """The module (``experiments/<module>.py``) that declares experiment ``name``."""
    get(name)
    return _MODULES[name]


def get(name: str) -> Experiment:
    """The declared experiment ``name``; ``ValueError`` listing the declared ones otherwise."""
    found = experiments()
    if name not in found:
        raise ValueError(f"unknown experiment {name!r}; declared: {', '.join(found) or 'none'}")
    return found[name]
