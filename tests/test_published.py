"""The README's tables of published full profiles come from the committed files: every number of its Tables V and
VI table (score per agent count), of its hole table (greedy score per view) and of its Table 4 (success rate and
agents at goal per intersection model) and of its swarm table (outcomes per method) is the one in
``experiments/published/<experiment>/table.md``."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WORLDS = {"Surrounded": "udan_surround", "Find-water": "udan_findwater"}
ALGOS = ("DQN", "VDN", "QMIX", "GCTDE-UDAN")


def _cells(line: str) -> list[str]:
    return [c.strip().strip("*").strip() for c in line.strip().strip("|").split("|")]


def _readme_scores() -> dict[str, dict[int, list[str]]]:
    """``{world: {agents: [DQN, VDN, QMIX, GCTDE-UDAN]}}`` of the README's full-profile table."""
    lines = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| full profile | agents |"))
    out: dict[str, dict[int, list[str]]] = {}
    world = ""
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        cells = _cells(ln)
        world = cells[0] or world
        if cells[1].isdigit():
            out.setdefault(world, {})[int(cells[1])] = cells[2:6]
    return out


def _published_scores(folder: str) -> dict[int, list[str]]:
    """``{agents: [per algorithm]}`` of the score table's "By n_agents" rows in a published ``table.md``."""
    text = (ROOT / "experiments" / "published" / folder / "table.md").read_text()
    section = text.split("### By n_agents", 1)[1].split("\n\n", 2)[1]
    rows = [_cells(ln) for ln in section.splitlines()]
    head, body = rows[0], rows[2:]
    counts = [int(re.search(r"\d+", h).group()) for h in head[2:-1]]
    by_algo = {r[0]: r[2:-1] for r in body}
    return {n: [by_algo[a][j] for a in ALGOS] for j, n in enumerate(counts)}


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_the_readmes_tables_v_and_vi_are_the_published_ones(world):
    readme = _readme_scores()[world]
    published = _published_scores(WORLDS[world])
    assert sorted(readme) == sorted(published) and len(readme) >= 4
    for n, values in readme.items():
        assert values == published[n], (world, n)


def test_the_readmes_hole_table_is_the_published_one():
    lines = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| full profile (20 x 20 board, 6 agents) |"))
    readme = {}
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        cells = _cells(ln)
        readme[cells[0].split()[0]] = cells[-1]
    table = (ROOT / "experiments" / "published" / "hole" / "table.md").read_text().splitlines()
    head = _cells(next(ln for ln in table if ln.startswith("| algorithm |")))
    row = _cells(next(ln for ln in table if ln.startswith("| per-agent DDQN |")))
    published = {h.split(":")[0]: v for h, v in zip(head, row, strict=True) if h.endswith(": ours") and v != "—"}
    assert readme == published and sorted(readme) == ["V2", "V4"]


def _metric_table(folder: str, title: str) -> dict[str, dict[str, str]]:
    """``{model column: {row label: cell}}`` of the metric table titled ``title`` in a published ``table.md``
    (the paper's columns left out)."""
    text = (ROOT / "experiments" / "published" / folder / "table.md").read_text()
    lines = text.split(f"## {title}", 1)[1].splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = [_cells(ln) for ln in itertools.takewhile(lambda ln: ln.startswith("|"), lines[first:])]
    head, body = rows[0], rows[2:]
    out: dict[str, dict[str, str]] = {}
    for j, h in enumerate(head):
        if j and h != "paper":
            out[h] = {r[0]: r[j] for r in body}
    return out


def _readme_table(heading: str) -> tuple[list[str], list[list[str]]]:
    """``(header cells, body rows' cells)`` of the README's table whose header line starts with ``heading``."""
    lines = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(heading))
    body = itertools.takewhile(lambda ln: ln.startswith("|"), lines[start + 2:])
    return _cells(lines[start]), [_cells(ln) for ln in body]


def test_the_readmes_table_4_is_the_published_one():
    _, rows = _readme_table("| full profile (5 seeds, 100 test episodes) |")
    published = _metric_table("intersection", "Table 4: success rate and agents reaching their goal per episode")
    readme = {cells[0]: {"success rate": cells[1], "agents at goal": cells[3]} for cells in rows}
    assert readme == published and len(readme) == 9


def test_the_readmes_swarm_table_is_the_published_one():
    head, rows = _readme_table("| swarm, full profile (4 seeds, 200 test episodes) |")
    published = _metric_table("swarm", "The greedy red team against the reference, per episode")
    readme = {f"MA-POCA {cells[0]}": dict(zip(head[1:], cells[1:], strict=True)) for cells in rows}
    picked = {model: {row: rows_[row] for row in head[1:]} for model, rows_ in published.items()}
    assert readme == picked and sorted(readme) == ["MA-POCA MARL", "MA-POCA MARL-BC"]


def test_the_swarm_snapshots_through_training_are_published():
    """Fig. 4's numbers: every seed's 10 snapshots of both methods against the reference, and MARL-BC's against
    MARL's on both sides; the README's figures are the published table's."""
    import csv

    rows = list(csv.DictReader((ROOT / "experiments/published/swarm/checkpoints.csv").open()))
    ref = [r for r in rows if r["opponent"] == "charge"]
    h2h = [r for r in rows if r["opponent"] == "MARL (head to head)"]
    assert {r["train"] for r in ref} == {"MARL", "MARL-BC"} and len(ref) == 2 * 4 * 10
    assert {(r["train"], r["side"]) for r in h2h} == {("MARL-BC", "0"), ("MARL-BC", "1")} and len(h2h) == 2 * 4 * 10
    table = (ROOT / "experiments/published/swarm/table.md").read_text()
    readme = (ROOT / "README.md").read_text()
    assert "| 1,748,992 | 0.03 ± 0.10 | 0.20 ± 0.24 |" in table and "0.03 ± 0.10 at 1.75M" in readme
    assert "| 249,856 | 0.01 ± 0.02 | 0.76 ± 0.14 |" in table and "0.76 ± 0.14 at 250K" in readme
    assert "| 999,424 | 0.02 ± 0.05 | 0.00 ± 0.01 | 0.98 ± 0.05 |" in table and "(0.02 ± 0.05 at 1M)" in readme
