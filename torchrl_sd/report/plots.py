"""PNG figures of the report (matplotlib without pyplot): docs/reports.md, "Curves"."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_sd.report import stats
from torchrl_sd.report.cells import Cells

#: Points of the common frame grid of an environment.
GRID_POINTS = 200
#: Bootstrap resamples of a curve's band where they are not enumerated (``--reps`` when lower).
BAND_REPS = 1000
_RANGE, _DEVIATION = " (max solid, min dashed)", "mean|r - 1|"
#: Diagnostic panels: title, metrics column(s) (solid, dashed), transform, y-scale, y label.
DIAGNOSTICS: tuple[tuple[str, tuple[str, ...], str, str, str], ...] = (
    ("surrogate variance", ("surrogate_variance",), "identity", "log", "variance"),
    ("log ratio range" + _RANGE, ("ratio_max", "ratio_min"), "log", "linear", "log r"),
    ("ratio mean bias  mean(r) - 1", ("ratio_mean_bias",), "identity", "linear", "mean(r) - 1"),
    ("kept fraction", ("kept_fraction",), "identity", "linear", "fraction"),
    ("early stop step (ESPO)", ("early_stop_step",), "identity", "linear", "step"),
    ("log ratio range after the step" + _RANGE, ("ratio_max_after", "ratio_min_after"))
    + ("log", "linear", "log r"),
    ("ratio deviation after the step  " + _DEVIATION, ("ratio_deviation_after",))
    + ("identity", "linear", _DEVIATION),
)


def slug(name: str) -> str:
    """A file-name-safe version of an environment name.

    >>> slug("ALE/Pong-v5")
    'ALE_Pong-v5'
    """
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_")


def _figure(width: float, height: float) -> Any:
    from matplotlib.figure import Figure

    # a fixed layout (set by _save): constrained layout doubles the drawing time
    return Figure(figsize=(width, height), dpi=100)


def _save(fig: Any, path: Path, nrows: int, title: bool = True) -> None:
    width, height = fig.get_size_inches()
    top, hspace = 1 - (0.6 if title else 0.35) / height, 0.5 if nrows > 1 else 0.2
    fig.subplots_adjust(0.8 / width, 0.5 / height, 1 - 0.15 / width, top, 0.3, hspace)
    fig.savefig(path)


def _colors(labels: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(labels) <= 10 else "tab20"]
    return {label: cmap(i % cmap.N) for i, label in enumerate(labels)}


def frame_grid(cells: Cells, env: str, column: str) -> np.ndarray:
    """The frame grid of ``env``'s curves of ``column`` (docs/reports.md, "Curves")."""
    logged = [
        run.column("frames")[np.isfinite(run.column("frames")) & np.isfinite(run.column(column))]
        for cell in cells.in_order([env])
        for run in cell.counted
    ]
    frames = np.unique(np.concatenate(logged)) if logged else np.array([])
    if len(frames) <= GRID_POINTS:
        return frames.astype(float)
    return np.linspace(frames[0], frames[-1], GRID_POINTS)


def seed_curves(
    runs: list, column: str, grid: np.ndarray, transform: str = "identity"
) -> np.ndarray:
    """``(n_runs, len(grid))``: each run's ``column`` over frames, interpolated onto ``grid``."""
    curves = []
    for run in runs:
        values = run.column(column)
        if transform == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                values = np.where(values > 0, np.log(np.where(values > 0, values, 1.0)), np.nan)
        curves.append(stats.interpolate_on_grid(run.column("frames"), values, grid))
    return np.array(curves).reshape(len(curves), len(grid))


def _draw(ax: Any, grid: np.ndarray, band: tuple, color: Any, label: str | None, **kw: Any) -> None:
    """A mean curve and its band; ``band`` is ``(mean, low, high)`` on ``grid``."""
    mean, low, high = band
    if not np.isfinite(mean).any():
        return
    marker = "o" if np.isfinite(mean).sum() < 2 else None  # a single point (e.g. one evaluation)
    ax.plot(grid, mean, color=color, label=label, linewidth=1.5, marker=marker, **kw)
    if np.isfinite(low).any():
        ax.fill_between(grid, low, high, color=color, alpha=0.2, linewidth=0)


def _mean_band(cells: Cells, curves: np.ndarray) -> tuple:
    if curves.size == 0:
        return (np.full(curves.shape[1:], np.nan),) * 3
    return stats.bootstrap_mean_interval(curves, min(cells.reps, BAND_REPS), cells.seed)


def frames_label(frames: float) -> str:
    """A frame count as a tick label.

    >>> [frames_label(f) for f in (0, 500, 50_000, 300_000, 1_500_000, 1e7)]
    ['0', '500', '50k', '300k', '1.5M', '10M']
    """
    for size, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(frames) >= size:
            return f"{frames / size:g}{suffix}"
    return f"{frames:g}"


def _frames_axis(ax: Any) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.set_xlabel("frames")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: frames_label(value)))
    ax.grid(alpha=0.3)


def plot_returns(cells: Cells, env: str, path: Path) -> bool:
    """Training return (and evaluation return, if logged) vs frames, per algorithm."""
    labels = [cell.label for cell in cells.in_order([env]) if cell.counted]
    grids = {column: frame_grid(cells, env, column) for column in ("train_return", "eval_return")}
    columns = [column for column, grid in grids.items() if grid.size]
    if not labels or "train_return" not in columns:
        return False
    colors = _colors(cells.labels)
    fig = _figure(6.0 * len(columns), 4.0)
    for ax, column in zip(fig.subplots(1, len(columns), squeeze=False)[0], columns, strict=True):
        for label in labels:
            runs = cells.get(env, label).counted
            band = _mean_band(cells, seed_curves(runs, column, grids[column]))
            _draw(ax, grids[column], band, colors[label], f"{label} (n={len(runs)})")
        _frames_axis(ax)
        name = column.replace("_", " ")
        ax.set_ylabel(name)
        ax.set_title(f"{env}: {name} (mean over seeds, 95% band)", fontsize=9)
        ax.legend(fontsize=8)
    _save(fig, path, 1, title=False)
    return True


def _variance_ratio_lines(cells: Cells, env: str, labels: list[str]) -> list[tuple]:
    """Per SD variant with its baseline on ``env``: its surrogate variance / the baseline's."""
    grid = frame_grid(cells, env, "surrogate_variance")
    lines = []
    for variant, baseline in cells.ordered_pairs():
        if variant not in labels or baseline not in labels:
            continue
        x = seed_curves(cells.get(env, variant).counted, "surrogate_variance", grid)
        y = seed_curves(cells.get(env, baseline).counted, "surrogate_variance", grid)
        if not (np.isfinite(x).any() and np.isfinite(y).any()):
            continue
        band = stats.bootstrap_ratio_interval(x, y, min(cells.reps, BAND_REPS), cells.seed)
        lines.append((variant, grid, band))
    return lines


def plot_diagnostics(cells: Cells, env: str, path: Path) -> bool:
    """The diagnostics over frames, one panel each with data, and the variance ratio."""
    labels = [cell.label for cell in cells.in_order([env]) if cell.counted]
    colors = _colors(cells.labels)
    panels = []
    for title, columns, transform, scale, ylabel in DIAGNOSTICS:
        lines = []
        for index, column in enumerate(columns):
            grid = frame_grid(cells, env, column)
            for label in labels:
                curves = seed_curves(cells.get(env, label).counted, column, grid, transform)
                if np.isfinite(curves).any():
                    lines.append((label, index, grid, _mean_band(cells, curves)))
        if lines:
            panels.append((title, scale, ylabel, lines))
        ratios = _variance_ratio_lines(cells, env, labels) if title == "surrogate variance" else []
        if ratios:
            lines = [(label, 0, grid, band) for label, grid, band in ratios]
            title = "surrogate variance / its baseline's (log scale)"
            panels.append((title, "ratio", "variant / baseline", lines))
    if not panels:
        return False
    ncols = min(3, len(panels))
    nrows = -(-len(panels) // ncols)
    fig = _figure(4.5 * ncols, 3.3 * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (title, scale, ylabel, lines) in zip(axes, panels, strict=False):
        low = min(np.nanmin(band[0]) for *_, band in lines)
        if scale in ("log", "ratio") and low > 0:
            ax.set_yscale("log")
        if scale == "ratio":
            ax.axhline(1.0, color="grey", linestyle=":", linewidth=1)
        for label, index, grid, band in lines:
            name = f"{label} (n={len(cells.get(env, label).counted)})" if index == 0 else None
            _draw(ax, grid, band, colors[label], name, linestyle="-" if index == 0 else "--")
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(ylabel, fontsize=8)
        _frames_axis(ax)
    # one legend for all panels: in the first empty slot, else in the first panel
    handles, names = axes[0].get_legend_handles_labels()
    for ax in axes[len(panels) :]:
        ax.set_axis_off()
    if len(panels) < len(axes):
        axes[len(panels)].legend(handles, names, loc="center", fontsize=9, frameon=False)
    else:
        axes[0].legend(handles, names, fontsize=7)
    fig.suptitle(f"{env}: diagnostics (mean over seeds, 95% band; n in the legend)", fontsize=10)
    _save(fig, path, nrows)
    return True


def write_figures(cells: Cells, out: Path) -> list[Path]:
    """Per environment its returns and diagnostics figures, into ``out``; the files written."""
    out.mkdir(parents=True, exist_ok=True)
    kinds = (("returns", plot_returns), ("diagnostics", plot_diagnostics))
    paths = [
        (out / f"{slug(env)}_{kind}.png", plot, env) for env in cells.envs for kind, plot in kinds
    ]
    return [path for path, plot, env in paths if plot(cells, env, path)]
