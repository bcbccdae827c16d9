"""The runs in cells (environment x algorithm), paired, ordered; the packaged ``shared/data``."""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from torchrl_sd.report import stats
from torchrl_sd.report.runs import FAMILIES, UNFINISHED, VARIANT_PREFIXES, Run


def env_key(name: str) -> str:
    """A spelling-independent key of an environment name.

    >>> env_key("HalfCheetah-v5"), env_key("ALE/Pong-v5"), env_key("dog_run"), env_key("walker.walk")
    ('halfcheetah', 'pong', 'dog-run', 'walker-walk')
    """
    base = re.sub(r"(NoFrameskip|Deterministic)?(-v\d+)?$", "", name.rsplit("/", 1)[-1])
    return base.lower().replace("_", "-").replace(".", "-")


def read_packaged_text(filename: str) -> str:
    """The text of a data file of this package (a copy of ``shared/data``)."""
    return resources.files(__package__).joinpath(filename).read_text()


@cache
def atari_reference_scores() -> dict[str, tuple[str, float, float]]:
    """env key (of the ALE id and of the game) -> ``(game, random, human)``, for the 55 games."""
    rows = csv.DictReader(io.StringIO(read_packaged_text("atari_reference_scores.csv")))
    entries = [(row, (row["game"], float(row["random"]), float(row["human"]))) for row in rows]
    return {env_key(row[key]): entry for row, entry in entries for key in ("ale_id", "game")}


@cache
def paper_env_order() -> dict[str, int]:
    """env key -> position of the task in the paper's tables (to order the rows like the paper)."""
    order: dict[str, int] = {}
    for filename, column in (("paper_mujoco_dmc.csv", "task"), ("paper_atari.csv", "game")):
        for row in csv.DictReader(io.StringIO(read_packaged_text(filename))):
            order.setdefault(env_key(row[column]), len(order))
    return order


#: Order of the baseline groups in the tables (others follow alphabetically).
BASELINE_ORDER: tuple[str, ...] = ("trpo", "ppo", "espo", "espo_mb")


@dataclass
class Cell:
    """The runs of one algorithm (label) on one environment, and their statistics."""

    env: str
    family: str
    label: str
    baseline: str
    counted: list[Run] = field(default_factory=list)
    mean: float | None = None
    std: float | None = None
    ci_low: float | None = None
    ci_high: float | None = None
    eval_mean: float | None = None
    eval_std: float | None = None
    eval_ci_low: float | None = None
    eval_ci_high: float | None = None
    n_eval: int = 0
    n_failed: int = 0
    n_unfinished: int = 0
    frames_min: float | None = None
    frames_max: float | None = None
    better_than_baseline: bool | None = None
    best_in_group: bool = False


@dataclass
class Cells:
    """All cells, with the row (environment) and column (label) order and the pairing."""

    cells: dict[tuple[str, str], Cell]
    envs: list[str]
    labels: list[str]
    family: dict[str, str]
    #: variant label -> the label of its baseline column
    pairs: dict[str, str]
    include_unfinished: bool
    notes: list[str]
    #: bootstrap replicates and seed of every interval of the report
    reps: int = 5000
    seed: int = 0

    def get(self, env: str, label: str) -> Cell | None:
        """The cell of an environment and label, if any run has them."""
        return self.cells.get((env, label))

    def in_order(self, envs: list[str] | None = None) -> list[Cell]:
        """The cells of ``envs`` (default: all), row by row, in column order."""
        envs = self.envs if envs is None else envs
        return [c for env in envs for la in self.labels if (c := self.get(env, la))]

    def envs_in(self, family: str) -> list[str]:
        """The environments of ``family``, in row order."""
        return [env for env in self.envs if self.family[env] == family]

    def ordered_pairs(self) -> list[tuple[str, str]]:
        """``(variant, baseline)`` label pairs in column order."""
        return [(label, self.pairs[label]) for label in self.labels if label in self.pairs]

    def families(self) -> list[str]:
        """The families present, in report order."""
        present = set(self.family.values())
        return [f for f in FAMILIES if f in present] + sorted(present - set(FAMILIES))

    def finals_by_task(self, envs: list[str]) -> dict[str, dict[str, list[float]]]:
        """label -> env -> the final returns of the counted runs."""
        out: dict[str, dict[str, list[float]]] = {}
        for cell in (c for c in self.in_order(envs) if c.counted):
            out.setdefault(cell.label, {})[cell.env] = [r.final_return for r in cell.counted]
        return out


def _pair_labels(runs: list[Run]) -> tuple[dict[str, str], list[str]]:
    """variant label -> baseline label, and notes on unpaired variants."""
    algo_of = {run.label: run.algo for run in runs}
    base_of = {run.label: run.baseline for run in runs}
    pairs, notes = {}, []
    for label in sorted(algo_of):
        algo, baseline = algo_of[label], base_of[label]
        if algo == baseline:
            continue
        candidates = [other for other in algo_of if algo_of[other] == baseline]
        if baseline + label[len(algo) :] in algo_of:
            pairs[label] = baseline + label[len(algo) :]
        elif baseline in algo_of:
            pairs[label] = baseline
        elif len(candidates) == 1:
            pairs[label] = candidates[0]
        elif candidates:
            notes.append(f"{label}: several {baseline} columns, so it is not paired with one")
    return pairs, notes


def _flatten(node: Any, prefix: str) -> dict[str, Any]:
    """A config's leaves by their dotted keys, as text."""
    if not isinstance(node, dict):
        return {prefix: repr(node)}
    return {k: v for key, val in node.items() for k, v in _flatten(val, f"{prefix}.{key}").items()}


def build_cells(
    runs: list[Run], include_unfinished: bool = False, reps: int = 5000, seed: int = 0
) -> Cells:
    """The runs with a readable config grouped into cells, with their statistics."""
    placed = [run for run in runs if run.label is not None and run.env is not None]
    pairs, notes = _pair_labels(placed)
    group = {run.label: pairs.get(run.label, run.label) for run in placed}  # its group's head
    family = {run.env: run.family for run in placed}
    algo = {run.label: run.algo for run in placed}
    cells: dict[tuple[str, str], Cell] = {}
    for run in placed:
        baseline = pairs.get(run.label, run.label if run.algo == run.baseline else run.baseline)
        key = (run.env, run.label)
        cell = cells.setdefault(key, Cell(run.env, run.family, run.label, baseline))
        if run.counted(include_unfinished):
            cell.counted.append(run)
        elif run.status != UNFINISHED:
            cell.n_failed += 1
        cell.n_unfinished += run.status == UNFINISHED
    for cell in cells.values():
        finals = [r.final_return for r in cell.counted]
        evals = [r.final_eval_return for r in cell.counted if r.final_eval_return is not None]
        cell.n_eval = len(evals)
        for prefix, values in (("", finals), ("eval_", evals)):
            mean = float(np.mean(values)) if values else None
            std = float(np.std(values, ddof=1)) if len(values) > 1 else None
            summary = (mean, std, *stats.mean_interval(values, reps, seed))
            for name, value in zip(("mean", "std", "ci_low", "ci_high"), summary, strict=True):
                setattr(cell, prefix + name, value)
        frames = [r.final_frames for r in cell.counted if r.final_frames is not None]
        cell.frames_min, cell.frames_max = (min(frames), max(frames)) if frames else (None, None)
        seeds = [r.seed for r in cell.counted]
        if len(set(seeds)) < len(seeds):
            notes.append(f"{cell.env} / {cell.label}: a seed appears in more than one counted run")
        flats = [_flatten(run.config.get("algo", {}), "algo") for run in cell.counted]
        keys = set().union(*flats) if len(flats) > 1 else set()
        if differing := sorted(k for k in keys if len({flat.get(k) for flat in flats}) > 1):
            notes.append(
                f"{cell.env} / {cell.label}: the runs differ in {', '.join(differing)}; "
                "they are pooled (split them with --group-by KEY)"
            )
    for cell in cells.values():
        other = cells.get((cell.env, cell.baseline))
        if cell.label != cell.baseline and other and None not in (cell.mean, other.mean):
            cell.better_than_baseline = cell.mean > other.mean

    def env_order(env: str) -> tuple:
        index = FAMILIES.index(family[env]) if family[env] in FAMILIES else len(FAMILIES)
        return (index, family[env], paper_env_order().get(env_key(env), 10**6), env)

    def label_order(label: str) -> tuple:
        head = group[label]
        index = BASELINE_ORDER.index(algo[head]) if algo[head] in BASELINE_ORDER else 99
        prefix = next((i for i, p in enumerate(VARIANT_PREFIXES) if label.startswith(p)), 3)
        return (index, head, label != head, prefix, label)

    groups: dict[tuple[str, str], list[Cell]] = {}  # bold: per env and group the highest mean
    for cell in (c for c in cells.values() if c.mean is not None):
        groups.setdefault((cell.env, group[cell.label]), []).append(cell)
    for members in groups.values():
        for cell in members:
            cell.best_in_group = len(members) > 1 and cell.mean == max(c.mean for c in members)
    envs, labels = sorted(family, key=env_order), sorted(group, key=label_order)
    return Cells(cells, envs, labels, family, pairs, include_unfinished, notes, reps, seed)
