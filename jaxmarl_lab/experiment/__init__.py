"""Experiments as declarations: a paper's table, its settings, algorithms and profiles; the library runs them.

    from jaxmarl_lab.experiment import Experiment, Profile, Test, TableSpec, Algo
    EXPERIMENT = Experiment(name="pursuit", ...)     # in experiments/<module>.py
    python -m jaxmarl_lab exp run pursuit --profile fast

Layers: :mod:`.spec` (what a declaration holds), :mod:`.programs` (compiled training, evaluation
and GIF programs), :mod:`.store` (the resumable run store), :mod:`.outputs` (tables, CSV, curves),
:mod:`.engine` (planning, resuming, the run, re-evaluation), :mod:`.registry` and :mod:`.cli`.
"""

from jaxmarl_lab.experiment.engine import Options, execute, plan_runs, reevaluate
from jaxmarl_lab.experiment.registry import experiments, get
from jaxmarl_lab.experiment.spec import (
                                         Algo,
                                         CellTable,
                                         Checkpoints,
                                         Experiment,
                                         MetricTable,
                                         Profile,
                                         TableSpec,
                                         Test,
                                         Variant,
                                         count_settings,
                                         parse_count,
)

__all__ = ["Algo", "CellTable", "Checkpoints", "Experiment", "MetricTable", "Options", "Profile", "TableSpec", "Test",
           "Variant", "count_settings", "execute", "experiments", "get", "parse_count", "plan_runs", "reevaluate"]
