"""What an experiment declares: the paper's table, its training and test settings, algorithms, profiles.

An experiment is data plus two small functions (the world of a setting, and which settings an
algorithm accepts); :mod:`jaxmarl_lab.experiment.engine` does the planning, compiling, training,
evaluation, storing and reporting for every declaration alike.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Algo", "CellTable", "Checkpoints", "Experiment", "MetricTable", "Profile", "TableSpec", "Test", "Variant",
           "count_settings", "parse_count"]


def parse_count(setting: str, n_max: int, unit: str = "agent") -> tuple[int, int]:
    """A training setting that is an agent count ``"10"`` or range ``"8-20"`` as ``(lo, hi)`` (``lo == hi``
    for a count); ``ValueError`` unless ``1 <= lo <= hi <= n_max``."""
    lo, sep, hi = setting.partition("-")
    try:
        counts = [int(lo), int(hi)] if sep else [int(lo)]
    except ValueError:
        counts = []
    if not counts or not all(1 <= c <= n_max for c in counts) or counts[0] > counts[-1]:
        raise ValueError(f"bad {unit} count {setting!r}: a count or range (lo-hi) of integers in 1..{n_max} "
                         f"(the worlds' n_max)")
    return counts[0], counts[-1]


def count_settings(option: str, n_max: int, unit: str = "agent") -> Callable[[str, str, bool], dict]:
    """A ``setting_world`` for experiments where every algorithm may train on any count or range of
    :func:`parse_count`: the world option ``option`` (a range as a pair) on ``n_max`` slots."""

    def setting_world(algo: str, setting: str, slot_dependent: bool) -> dict:
        lo, hi = parse_count(setting, n_max, unit)
        return {option: (lo, hi) if "-" in setting else lo, "n_max": n_max}

    return setting_world


@dataclass(frozen=True)
class Algo:
    """One algorithm of the table: its registered learner name, the label the table prints and a colour."""

    name: str  # a name of jaxmarl_lab.learners.algorithms()
    label: str
    colour: str = "tab:gray"
    emphasis: bool = False  # drawn with a thicker line (the paper's method)


@dataclass(frozen=True)
class Test:
    """A test setting: the world overrides its episodes are played on, and the seed that draws them."""

    name: str
    world: Mapping[str, Any]
    seed: int  # draws the test episodes: every model of the experiment plays the same ones
    # world state fields drawn per episode (e.g. "n_agents", "n_obstacles") that split the test's episodes into
    # cells: every model's return per cell goes to cells.csv and the experiment's cell tables
    cells: tuple[str, ...] = ()
    own: bool = False  # play each run's own training world (its setting's overrides, then ``world``'s)


@dataclass(frozen=True)
class Variant:
    """A test of the same models with a changed config (e.g. communication off), on the episodes of ``test``.

    ``config(cfg)`` returns the changed config, or None where the variant does not apply to that learner.
    """

    name: str
    test: str
    config: Callable[[Any], Any | None]
    title: str  # the heading of its table in table.md
    column: str  # the header of the variant's column ("test 8-20, codes 0")
    gain: str = "gain"  # the header of the (test - variant) column


@dataclass(frozen=True)
class TableSpec:
    """The paper's table: rows are algorithms, columns training settings, cells the return on one test (or with
    ``metric`` the per-seed mean episode sum of that scalar metric of the world's ``info``, described by ``label``).

    Where the paper shows a figure rather than a table, its cells are words (what the figure shows of
    that algorithm) and ``observations`` say what the paper reads from the figure."""

    title: str
    test: str  # the test setting the cells report
    columns: tuple[str, ...]  # training settings, in the paper's order
    paper: Mapping[str, Mapping[str, float | str]]  # algo -> column -> the paper's number (or words)
    caption: str = ""  # what the numbers are (markdown)
    observations: tuple[str, ...] = ()  # the paper's statements about the results, said under the table
    metric: str = "return"
    label: str = ""  # what the numbers are (default: the experiment's metric, or the metric's name)
    # say, per pair of algorithms with the paper's numbers, whether the paper's order holds in ours (in each column
    # both have, else between each one's best column in the paper)
    ordering: bool = False


@dataclass(frozen=True)
class MetricTable:
    """A paper table of world metrics on one test: a row per ``(row label, metric name)`` of ``rows`` (the metric:
    a scalar of the world's ``info`` summed over each episode), a column per algorithm and training setting with
    ours (the greedy policy's per-seed mean over the test's episodes) beside ``paper`` (algo -> training setting ->
    one number per row) where the paper has that pair; ``metrics_<name>.csv`` holds every seed's numbers."""

    name: str  # the file's stem: metrics_<name>.csv
    title: str
    test: str
    rows: tuple[tuple[str, str], ...]  # (row label, metric name)
    paper: Mapping[str, Mapping[str, tuple[float, ...]]] = field(default_factory=dict)
    caption: str = ""
    observations: tuple[str, ...] = ()


@dataclass(frozen=True)
class Checkpoints:
    """Models through training (the profile's :attr:`Profile.checkpoints` snapshots of every seed, evenly spaced):
    each plays the ``test`` setting (a fixed reference opponent), and for each pair of training settings of one
    algorithm in ``head_to_head`` that both ran, the first's snapshot plays the second's of the same seed and
    checkpoint (greedy both, in the test's world with the opponent replaced) once per world override of
    ``sides`` (e.g. the two teams swapped). The number is the table's metric (or the return) of the learning
    team, per episode, and so are the world metrics of ``metrics`` (more columns: a head-to-head's losses are its
    rival's wins); ``checkpoints.csv``, ``checkpoints.png`` (the table's metric) and a table in ``table.md``."""

    test: str
    head_to_head: tuple[tuple[str, str], ...] = ()
    sides: tuple[Mapping[str, Any], ...] = ({},)
    episodes: int = 32  # test episodes per snapshot and per side of a match (at most the profile's eval_episodes)
    metrics: tuple[str, ...] = ()  # world metrics recorded beside the table's (e.g. "loss", "tie")


@dataclass(frozen=True)
class CellTable:
    """A paper table over one test's cells (:attr:`Test.cells`): a row per value of the field ``rows``, a
    column per value of ``columns``, one table per trained model, ours beside ``paper`` (algo -> ``{(row
    value, column value): number}``); drawn as heat maps and, per column value, as grouped bars. Its numbers
    are the greedy policy's mean per-agent episode return, or with ``metric`` the episode sum of that
    scalar metric of the world's ``info`` (e.g. Surrounded's ``target_score``), described by ``label``."""

    name: str  # the files' stem: heatmap_<name>.png, bars_<name>.png
    title: str
    test: str
    rows: str
    columns: str
    paper: Mapping[str, Mapping[tuple[int, int], float]] = field(default_factory=dict)
    caption: str = ""
    observations: tuple[str, ...] = ()
    metric: str = "return"
    label: str = ""  # what the numbers are (default: the experiment's metric, or the metric's name)
    higher_is_better: bool = True  # for the agents (False: e.g. the target's score, the longer held the lower)


@dataclass(frozen=True)
class Profile:
    """One size of the experiment: budgets, seeds, training settings per algorithm, tests, overrides."""

    name: str
    seeds: int  # per run; ``algo_seeds`` overrides it per algorithm
    settings: Mapping[str, tuple[str, ...]]  # algo -> its training settings
    eval_episodes: int  # test episodes per model and test setting
    budget_s: float  # wall-time budget of the whole experiment
    tests: tuple[str, ...]  # names of the experiment's tests; the table's test first
    gif_steps: int = 100
    learner: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # per algo; keys a config lacks dropped
    world: Mapping[str, Any] = field(default_factory=dict)  # overrides of every world (train and test)
    variants: bool = True  # also run the experiment's variants
    fast_compile: bool = False  # programs.FAST_COMPILE: a fraction of the compile time, slower code
    algo_seeds: Mapping[str, int] = field(default_factory=dict)
    note: str = ""  # said in table.md (e.g. "not the paper's setting")
    checkpoints: int = 0  # snapshots of every seed through training, for the experiment's Checkpoints (0: none)

    def seeds_of(self, algo: str) -> int:
        """Seeds per run of ``algo``."""
        return int(self.algo_seeds.get(algo, self.seeds))

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


@dataclass(frozen=True)
class Experiment:
    """A paper's table as a declaration; see :mod:`jaxmarl_lab.experiment`.

    ``setting_world(algo, setting, slot_dependent)`` gives the world overrides of a training
    setting (None: not a setting of that algorithm; ``ValueError``: a malformed one); it is told
    whether the learner's parameter shapes depend on the number of slots, so that a world can be
    built wide enough for every test. ``world_name`` is the registered world every setting and
    test builds on, ``env_steps_per_episode`` what an "episode" on the curves' axis is.
    """

    name: str  # python -m jaxmarl_lab exp run NAME
    title: str
    world_name: str
    algos: tuple[Algo, ...]
    tests: tuple[Test, ...]
    table: TableSpec
    profiles: Mapping[str, Profile]
    setting_world: Callable[[str, str, bool], dict | None]
    variants: tuple[Variant, ...] = ()
    cell_tables: tuple[CellTable, ...] = ()
    metric_tables: tuple[MetricTable, ...] = ()  # tables of world metrics (a row per metric) on one test each
    # training curves per episode beside the return's: a world metric (or "team_return", every agent's return
    # summed), a ratio of two ("order_steps/delivered": their episode sums' quotient) or a trainer metric
    # ("train/loss") -> its axis label ("conflicts per episode"); curves_<stem>.png and episode_curves.csv
    curve_metrics: Mapping[str, str] = field(default_factory=dict)
    # trainer metrics (e.g. "entropy") whose mean over each seed's last tenth of updates goes to results.csv as the
    # column "train/<name>", on the rows of the runs whose learner reports it
    train_metrics: tuple[str, ...] = ()
    # maps of the world's info (2-D entries, e.g. "locations") -> a title: their sums over the main table's test
    # episodes drawn per model as heat maps, maps_<name>.png and maps_<name>.csv
    maps: Mapping[str, str] = field(default_factory=dict)
    unit: str = "agents"  # what a setting counts, for the console ("QMIX on 10 wolves")
    metric: str = "average per-agent episode return"
    gif: str = "episode.gif"
    slots_key: str = "n_max"  # the world option that sets the number of agent slots
    preset: str | None = None  # the learner presets' world (jaxmarl_lab.config.PRESETS); default world_name
    choices: tuple[str, ...] = ()  # the choices where the paper is silent, for config.json
    line_styles: Mapping[str, str] = field(default_factory=dict)  # training setting -> matplotlib style
    # (algo, training setting) -> that run's learner options (over the profile's; --set wins): a paper's per-setting
    # hyperparameters (a decision rate's own gamma and target period)
    setting_learner: Callable[[str, str], dict] | None = None
    # (algo, training setting, its learner config) -> the curriculum that setting trains through (a sequence of
    # jaxmarl_lab.curriculum.Stage: env-steps, world and learner options over the setting's), or None: no curriculum
    setting_stages: Callable[[str, str, Any], Any] | None = None
    default_profile: str = "full"
    checkpoints: Checkpoints | None = None  # models through training against a reference and each other

    def __post_init__(self) -> None:
        names = [a.name for a in self.algos]
        tests = [t.name for t in self.tests]
        if len(set(names)) != len(names) or len(set(tests)) != len(tests):
            raise ValueError(f"experiment {self.name!r}: algorithm and test names must be unique")
        if self.table.test not in tests:
            raise ValueError(f"experiment {self.name!r}: the table's test {self.table.test!r} is not a test")
        for v in self.variants:
            if v.test not in tests or v.name in tests:
                raise ValueError(f"experiment {self.name!r}: variant {v.name!r} needs a test of its own name's "
                                 f"base ({v.test!r}) and a name no test has")
        for c in self.cell_tables:
            t = next((t for t in self.tests if t.name == c.test), None)
            if t is None or {c.rows, c.columns} - set(t.cells):
                raise ValueError(f"experiment {self.name!r}: cell table {c.name!r} needs a test {c.test!r} whose "
                                 f"cells include {c.rows!r} and {c.columns!r}")
        tables = [m.name for m in self.metric_tables]
        for m in self.metric_tables:
            if m.test not in tests or tables.count(m.name) > 1:
                raise ValueError(f"experiment {self.name!r}: metric table {m.name!r} needs a test of the experiment "
                                 f"(got {m.test!r}; tests: {', '.join(tests)}) and a name no other metric table has")
        for p in self.profiles.values():
            bad = [t for t in p.tests if t not in tests] + [a for a in p.settings if a not in names]
            if bad:
                raise ValueError(f"experiment {self.name!r}, profile {p.name!r}: unknown test(s)/algo(s) {bad}")
            if p.checkpoints and self.checkpoints is None:
                raise ValueError(f"experiment {self.name!r}, profile {p.name!r}: checkpoints={p.checkpoints} need "
                                 f"the experiment's Checkpoints (what the snapshots play)")
        c = self.checkpoints
        if c is not None and (c.test not in tests or c.episodes < 1 or not c.sides
                              or any(len(p) != 2 or p[0] == p[1] for p in c.head_to_head)):
            raise ValueError(f"experiment {self.name!r}: checkpoints need a test of the experiment (got {c.test!r}), "
                             f"episodes >= 1, at least one side and head-to-head pairs of two training settings")
        if self.default_profile not in self.profiles:
            raise ValueError(f"experiment {self.name!r}: no profile {self.default_profile!r}")

    def algo(self, name: str) -> Algo:
        """The declared algorithm ``name``."""
        return next(a for a in self.algos if a.name == name)

    def test(self, name: str) -> Test:
        """The test (or a variant's base test) of this name."""
        for v in self.variants:
            if v.name == name:
                name = v.test
        return next(t for t in self.tests if t.name == name)

    @property
    def algo_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.algos)

    def label(self, algo: str) -> str:
        """The table's label of an algorithm."""
        return self.algo(algo).label
