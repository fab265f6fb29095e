"""The ``docs/`` pages, written from the code so that they stay true: one per world and one per learner family.

    python -m jaxmarl_lab docs            # (re)write docs/
    python -m jaxmarl_lab docs --check    # exit 1 if docs/ differs from what the code gives (tests/test_docs.py)

A world's page holds its spaces as ``envs_jax.make(name)`` builds them, its rules (the world module's
docstring), every option of its config dataclass with the default and the comment beside it in the source,
its ``small`` version, and the experiments that train on it: each training setting's world options and the
choices each experiment made where its paper is silent (its deviations). A learner family's page holds its
module's docstring, its algorithms, every option of its config and the worlds with a preset
(:data:`jaxmarl_lab.config.PRESETS`).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
from importlib import import_module
from pathlib import Path
from typing import Any

import envs_jax
from envs_jax.core import Env
from jaxmarl_lab.config import PRESETS
from jaxmarl_lab.learners import algorithms, config_class, family

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
HEADER = "<!-- written by `python -m jaxmarl_lab docs` from the code: edit the code, then run it again -->"


def markdown(text: str) -> str:
    """A docstring's reST roles as markdown code (``:class:`~a.B``` -> ```B```, ``:mod:`a.b``` -> ```a.b```)."""
    return re.sub(r":(?:mod|class|func|meth|data|attr|obj):`(~?)([^`]+)`",
                  lambda m: f"``{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}``", text)


def field_notes(cls: type) -> dict[str, str]:
    """``{field: its comment}`` of a dataclass: the comment after it on its line, after the full-line comments
    just above it."""
    notes: dict[str, str] = {}
    above: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        s = line.strip()
        if s.startswith("#"):
            above.append(s.lstrip("#").strip())
            continue
        m = re.match(r"(\w+)\s*:[^=#]*(=[^#]*)?(#\s*(.*))?$", s)
        if m and m.group(1) in {f.name for f in dataclasses.fields(cls)}:
            notes[m.group(1)] = " ".join([*above, m.group(4) or ""]).strip()
        above = []
    return notes


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        return repr(f.default)
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return repr(f.default_factory())  # type: ignore[misc]
    return "(required)"


def options_table(cls: type) -> list[str]:
    """A markdown table of a config dataclass: option, default, what it is."""
    notes = field_notes(cls)
    rows = ["| option | default | what it is |", "|---|---|---|"]
    for f in dataclasses.fields(cls):
        rows.append(f"| `{f.name}` | `{_default(f)}` | {notes.get(f.name, '').replace('|', '/')} |")
    return rows


def _spec_text(env: Env) -> str:
    spec = env.action_spec
    if isinstance(spec, dict):
        return "{" + ", ".join(f"{k!r}: {v!r}" for k, v in spec.items()) + "}"
    return repr(spec)


def _doc(module_name: str) -> str:
    """A module's docstring as markdown."""
    return markdown(inspect.cleandoc(import_module(module_name).__doc__ or ""))


def _algos(fam: str) -> list[str]:
    """The algorithms of the learner family ``fam``."""
    return [a for a in algorithms() if family(a) == fam]


def _facts(env: Env) -> list[str]:
    lo, hi = env.agent_range
    dtype = getattr(env.obs_dtype, "__name__", str(env.obs_dtype))
    inverse = 1 / env.obs_scale
    scale = "" if env.obs_scale == 1 else (f", divided by {round(inverse)} for its meaning"
                                           if abs(inverse - round(inverse)) < 1e-6 else
                                           f", times {env.obs_scale:g} for its meaning")
    channels = f"; channels {', '.join(f'`{c}`' for c in env.obs_channels)}" if env.obs_channels else ""
    rows = [
        ("agent slots (`n_max`)", str(env.n_max)),
        ("agents at the start of an episode (`agent_range`)", str(lo) if lo == hi else f"{lo} to {hi}"),
        ("observation per agent", f"{dtype} {tuple(env.obs_shape)}{scale}{channels}"),
        ("action spec", f"`{_spec_text(env)}`"),
        ("global state", "none" if env.state_shape is None else str(tuple(env.state_shape))),
        ("time limit (`max_steps`)", str(env.max_steps)),
        ("episodes can end early", "yes" if env.ends_early else "no"),
        ("per-step metrics (`info`)", ", ".join(f"`{k}`" for k in env.info_spec()) or "none"),
    ]
    return ["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]


def _experiments() -> dict[str, Any]:
    from jaxmarl_lab.experiment import registry

    return registry.experiments()


def _experiment_section(exp: Any) -> list[str]:
    full = exp.profiles.get("full") or next(iter(exp.profiles.values()))
    out = [f"### `make exp-{exp.name}`: {exp.title}", ""]
    rows = []
    for a in exp.algos:
        for s in full.settings.get(a.name, ()):
            world = {**full.world, **(exp.setting_world(a.name, s, False) or {})}
            rows.append(f"| {a.label} | `{s}` | `{world}` |")
    if rows:
        out += [f"Training settings of its `{full.name}` profile and the world options each trains on:", "",
                "| algorithm | setting | world options |", "|---|---|---|", *rows, ""]
    if exp.choices:
        out += ["Choices where the paper is silent or that differ from it:", "",
                *(f"* {c}" for c in exp.choices), ""]
    return out


def world_page(name: str, env: Env, experiments: dict[str, Any]) -> str:
    """The page of the registered world ``name`` (``env``: it with its defaults)."""
    module = type(env).__module__
    doc = _doc(module)
    rules = doc.split("\n", 1)[1].strip() if "\n" in doc else ""
    cfg = type(env.cfg)
    parts = [HEADER, "", f"# `{name}`", "", doc.splitlines()[0], "",
             f"`envs_jax.make({name!r}, **options)` builds it (`{type(env).__name__}` in "
             f"`{module.replace('.', '/')}.py`); `envs_jax.make({name!r}, **{type(env).small!r})` is "
             "the small version the tests and smoke runs use.", "",
             "## Spaces (the defaults)", "", *_facts(env), "",
             "## Rules", "", rules, "",
             f"## Options (`{cfg.__name__}`)", "", *options_table(cfg), ""]
    used = [e for e in experiments.values() if e.world_name == name]
    if used:
        parts += ["## In the experiments", ""]
        for exp in used:
            parts += _experiment_section(exp)
    return "\n".join(parts).rstrip() + "\n"


def learner_page(fam: str) -> str:
    """The page of the learner family ``fam`` (``value``, ``ppo``, ``coma``, ``udan``)."""
    algos = _algos(fam)
    cls = config_class(algos[0])
    module = cls.__module__  # the family's module holds its config
    doc = _doc(module)
    presets = sorted(w for w, by in PRESETS.items() if fam in by)
    parts = [HEADER, "", f"# The `{fam}` learners: {', '.join(f'`{a}`' for a in algos)}", "",
             f"`make_train({cls.__name__}(algo=...), env)` (`{module.replace('.', '/')}.py`); "
             f"`learner_config(world, algo, overrides)` starts from the world's preset "
             f"(`jaxmarl_lab/config.py`; presets for {', '.join(f'`{w}`' for w in presets) or 'no world'}).", "",
             *doc.splitlines(), "", f"## Options (`{cls.__name__}`)", "", *options_table(cls), ""]
    return "\n".join(parts).rstrip() + "\n"


def index_page(worlds: dict[str, Env], families: list[str]) -> str:
    lines = [HEADER, "", "# jaxmarl_lab documentation", "",
             "The project's front door is the [README](../README.md); these pages give every world and learner "
             "family in full.", "", "## Worlds", "", "| world | agent slots | actions | what it is |",
             "|---|---|---|---|"]
    for name, env in worlds.items():
        summary = _doc(type(env).__module__).splitlines()[0]
        lines.append(f"| [`{name}`](worlds/{name}.md) | {env.n_max} | `{_spec_text(env)}` | "
                     f"{summary.replace('|', '/')} |")
    lines += ["", "## Learners", ""]
    for fam in families:
        algos = ", ".join(f"`{a}`" for a in _algos(fam))
        lines.append(f"* [`{fam}`](learners/{fam}.md): {algos}")
    return "\n".join(lines) + "\n"


def pages() -> dict[str, str]:
    """``{path under docs/: text}`` of every page."""
    worlds = {w: envs_jax.make(w) for w in envs_jax.list_envs()}
    families = list(dict.fromkeys(family(a) for a in algorithms()))
    experiments = _experiments()
    out = {"README.md": index_page(worlds, families)}
    out.update({f"worlds/{w}.md": world_page(w, env, experiments) for w, env in worlds.items()})
    out.update({f"learners/{f}.md": learner_page(f) for f in families})
    return out


def stale(root: Path = DOCS) -> list[str]:
    """The pages under ``root`` that differ from the code's (missing ones included), and pages the code has no
    more."""
    want = pages()
    have = {str(p.relative_to(root)) for p in root.rglob("*.md")} if root.is_dir() else set()
    diff = [k for k, v in want.items() if not (root / k).is_file() or (root / k).read_text() != v]
    return sorted(diff + sorted(have - set(want)))


def write(root: Path = DOCS) -> list[Path]:
    """Write every page under ``root`` (removing pages the code has no more); the paths written."""
    want = pages()
    for old in (root.rglob("*.md") if root.is_dir() else []):
        if str(old.relative_to(root)) not in want:
            old.unlink()
    written = []
    for rel, text in want.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxmarl_lab docs", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DOCS, help="the docs folder (default: the repository's docs/)")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 where a page differs from the code")
    args = p.parse_args(argv)
    if args.check:
        bad = stale(args.out)
        for rel in bad:
            print(f"stale: {args.out / rel}", file=sys.stderr)
        if bad:
            print("run `python -m jaxmarl_lab docs` to rewrite them", file=sys.stderr)
        return 1 if bad else 0
    paths = write(args.out)
    print(f"wrote {len(paths)} pages under {args.out}")
    return 0
