"""
The paper's figures from this package's outputs: the pool's Pareto front (Fig. 1a), learning curves (Fig. 3, 7, 8) and
the bandit's selection heat map (Fig. 6, 12).

matplotlib is optional (``pip install sb3_hip3[extra]``) and imported only when a figure is drawn. Figures are drawn
on matplotlib's Agg canvas directly, never through ``pyplot``, so plotting neither opens windows nor changes the
backend of the caller's interactive session, and it works in worker processes without a display. Every function
writes its PNG atomically (a temporary file in the same folder, then ``os.replace``), so a reader never sees a
half-written image, and returns the path.
"""

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from sb3_hip3.common.io import atomic_path
from sb3_hip3.common.pareto import non_dominated_mask

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Resolution of the written images; with the figure sizes below, a 6.4 x 4.8 inch figure is 768 x 576 pixels.
DPI = 120

#: ``(steps, values)``: values (T,) for one run, or (n_seeds, T) for several seeds on the same steps.
CurveArrays = tuple[np.ndarray | Sequence[float], np.ndarray | Sequence[Any]]


def _new_figure(figsize: tuple[float, float]) -> "Figure":
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as error:
        raise ImportError("sb3_hip3.plots needs matplotlib: pip install sb3_hip3[extra]") from error
    figure = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save(figure: "Figure", path: str | os.PathLike) -> Path:
    final = Path(path)
    with atomic_path(final) as tmp:
        # The temporary name ends in ".tmp", so the format cannot be inferred from it.
        figure.savefig(tmp, format="png", dpi=DPI)
    return final


def plot_pareto_front(
    objectives: np.ndarray | Sequence[Sequence[float]],
    path: str | os.PathLike,
    non_dominated: np.ndarray | Sequence[bool] | None = None,
    reference_vectors: np.ndarray | Sequence[Sequence[float]] | None = None,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    groups: np.ndarray | Sequence[int] | None = None,
) -> Path:
    """
    The pool's policies in objective space (paper Fig. 1a), written as a PNG: see :func:`pareto_front_figure`.

    :return: the written path.
    """
    return _save(pareto_front_figure(objectives, non_dominated, reference_vectors, labels, title, groups), path)


def _pareto_inputs(
    objectives: Any, non_dominated: Any, reference_vectors: Any, labels: Any, groups: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """:func:`pareto_front_figure`'s inputs checked and as arrays: points, front mask, vectors, group per point."""
    points = np.asarray(objectives, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"objectives must have shape (n >= 1, 2), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("objectives contain NaN or infinite values")
    if non_dominated is None:
        front = non_dominated_mask(points)
    else:
        front = np.asarray(non_dominated)
        if front.shape != (len(points),) or front.dtype != bool:
            raise ValueError(f"non_dominated must be a bool mask of shape ({len(points)},), got {front.dtype} {front.shape}")
    vectors = None
    if reference_vectors is not None:
        vectors = np.asarray(reference_vectors, dtype=np.float64)
        if vectors.ndim != 2 or vectors.shape[1] != 2 or not np.isfinite(vectors).all():
            raise ValueError(f"reference_vectors must be a finite array of shape (m, 2), got {vectors.shape}")
        if np.any(np.linalg.norm(vectors, axis=1) == 0):
            raise ValueError("reference_vectors must not contain the zero vector (it has no direction)")
    if labels is not None and len(labels) != len(points):
        raise ValueError(f"labels must have one entry per point ({len(points)}), got {len(labels)}")
    group = np.zeros(len(points), dtype=int) if groups is None else np.asarray(groups)
    n_groups = max(int(group.max()) + 1, 0 if vectors is None else len(vectors))
    if group.shape != (len(points),) or group.min() < 0 or (vectors is not None and n_groups > len(vectors)):
        raise ValueError(f"groups must hold one reference-vector index per point, got {group.tolist()}")
    return points, front, vectors, group


def pareto_front_figure(
    objectives: np.ndarray | Sequence[Sequence[float]],
    non_dominated: np.ndarray | Sequence[bool] | None = None,
    reference_vectors: np.ndarray | Sequence[Sequence[float]] | None = None,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    groups: np.ndarray | Sequence[int] | None = None,
) -> "Figure":
    """
    Scatter the pool's policies in objective space: each coloured by the reference vector it was trained toward,
    filled when on the non-dominated front (joined by a black line), hollow when dominated. The legend names the
    front, the dominated points (only when there are some) and each reference vector with its value, whose ray from
    the origin is drawn in the same colour; labels stay in the legend, so they never overlap, whatever the pool size.

    :param objectives: (n, 2) array of ``(J_r, J_u)`` per policy (raw or normalized: the axes take them as given).
    :param non_dominated: (n,) bool mask of the front; ``None`` computes it by
        :func:`sb3_hip3.common.pareto.non_dominated_mask` (both objectives maximised).
    :param reference_vectors: optional (m, 2) reference vectors, drawn as rays from the origin to the edge of the
        plot. Only their direction is drawn, which is what the cosine constraint uses; in a raw objective space
        (not normalized to [0, 1]) the rays show directions in that space.
    :param labels: optional (n,) names written next to the points (for small pools).
    :param title: figure title.
    :param groups: optional (n,) index of each policy's reference vector (a row of ``reference_vectors`` when given).
    """
    points, front, vectors, group = _pareto_inputs(objectives, non_dominated, reference_vectors, labels, groups)
    n_groups = max(int(group.max()) + 1, 0 if vectors is None else len(vectors))
    from matplotlib import colormaps
    from matplotlib.lines import Line2D

    palette = colormaps["tab10" if n_groups <= 10 else "viridis"]
    colors = [palette(g if n_groups <= 10 else g / max(n_groups - 1, 1)) for g in range(n_groups)]
    figure = _new_figure((6.4, 4.8))
    axes = figure.add_subplot()
    for g in range(n_groups):
        members = group == g
        on_front, dominated = points[members & front], points[members & ~front]
        axes.scatter(on_front[:, 0], on_front[:, 1], s=36, color=colors[g], edgecolors="black", linewidths=0.6, zorder=3)
        axes.scatter(dominated[:, 0], dominated[:, 1], s=30, facecolors="none", edgecolors=colors[g], linewidths=1.2, zorder=2)
    front_points = points[front][np.argsort(points[front, 0], kind="stable")]
    axes.plot(front_points[:, 0], front_points[:, 1], "-", color="black", linewidth=1.0, zorder=1)
    if labels is not None:
        for (x, y), label in zip(points, labels):
            axes.annotate(str(label), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
    handles = [Line2D([], [], color="black", marker="o", markerfacecolor="0.5", label=f"non-dominated ({front.sum()})")]
    if (~front).any():
        handles.append(
            Line2D(
                [],
                [],
                linestyle="none",
                marker="o",
                markerfacecolor="none",
                color="0.4",
                label=f"dominated ({(~front).sum()})",
            )
        )
    if vectors is not None:
        _draw_rays(axes, points, vectors, colors)
        handles += [
            Line2D([], [], linestyle="--", color=colors[i], label=f"v{i + 1} = ({v[0]:.2f}, {v[1]:.2f})")
            for i, v in enumerate(vectors)
        ]
    elif groups is not None:
        handles += [
            Line2D([], [], linestyle="none", marker="o", color=colors[g], label=f"vector {g + 1}") for g in range(n_groups)
        ]
    axes.set_xlabel("J_r (model return)")
    axes.set_ylabel("J_u (model certainty)")
    axes.grid(True, alpha=0.3)
    # Outside the axes when there are many entries, so the legend never hides the points.
    location = {"loc": "best"} if len(handles) <= 6 else {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}
    axes.legend(handles=handles, fontsize=7, **location)
    if title:
        axes.set_title(title)
    return figure


def _draw_rays(axes: Any, points: np.ndarray, vectors: np.ndarray, colors: Sequence[Any]) -> None:
    """Rays from the origin along each vector, long enough to cross a box that holds the origin and every point."""
    low = np.minimum(points.min(axis=0), 0.0)
    high = np.maximum(points.max(axis=0), 0.0)
    span = np.where(high - low > 0, high - low, 1.0)
    low, high = low - 0.05 * span, high + 0.05 * span
    for index, vector in enumerate(vectors):
        direction = vector / np.linalg.norm(vector)
        # Largest t with t * direction still inside [low, high] in both coordinates.
        limits = [(high[k] if direction[k] > 0 else low[k]) / direction[k] for k in range(2) if direction[k] != 0]
        t = min(limits)
        axes.plot([0.0, t * direction[0]], [0.0, t * direction[1]], "--", color=colors[index], linewidth=1.0, alpha=0.8)
    axes.set_xlim(low[0], high[0])
    axes.set_ylim(low[1], high[1])


def _curve_stats(curve: pd.DataFrame | CurveArrays, x: str, y: str, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean and sample std over seeds (0 for a single seed, as the report's tables) of one method's curve."""
    if isinstance(curve, pd.DataFrame):
        missing = [column for column in (x, y) if column not in curve.columns]
        if missing:
            raise ValueError(f"curve {name!r} lacks column(s) {missing}; it has {list(curve.columns)}")
        if len(curve) == 0:
            raise ValueError(f"curve {name!r} is empty")
        # Each seed counts once per step: a seed evaluated twice at a step is averaged before the spread over seeds.
        keys = [x, "seed"] if "seed" in curve.columns else [x]
        per_seed = curve.groupby(keys, sort=True)[y].mean().reset_index()
        grouped = per_seed.groupby(x, sort=True)[y]
        return (
            grouped.mean().index.to_numpy(dtype=np.float64),
            grouped.mean().to_numpy(dtype=np.float64),
            grouped.std(ddof=1).fillna(0.0).to_numpy(dtype=np.float64),
        )
    if not isinstance(curve, tuple | list) or len(curve) != 2:
        raise ValueError(f"curve {name!r} must be a DataFrame or a (steps, values) pair, got {type(curve).__name__}")
    steps = np.asarray(curve[0], dtype=np.float64)
    values = np.asarray(curve[1], dtype=np.float64)
    if values.ndim == 1:
        values = values[None, :]
    if steps.ndim != 1 or len(steps) == 0 or values.ndim != 2 or values.shape[1] != len(steps):
        raise ValueError(
            f"curve {name!r}: steps must be (T >= 1,) and values (T,) or (n_seeds, T), got {steps.shape} and {values.shape}"
        )
    std = values.std(axis=0, ddof=1) if len(values) > 1 else np.zeros(len(steps))
    return steps, values.mean(axis=0), std


def plot_learning_curves(
    curves: Mapping[str, pd.DataFrame | CurveArrays],
    path: str | os.PathLike,
    x: str = "online_steps",
    y: str = "normalized_score",
    title: str | None = None,
) -> Path:
    """
    One line per method: the mean over seeds against the online steps, with a ± one standard deviation band when
    there are several seeds (sample std over the seeds present at each step).

    :param curves: method name -> its evaluations: a DataFrame with columns ``x``, ``y`` and optionally ``seed``
        (the benchmark's CSV rows), or a ``(steps, values)`` pair with values of shape (T,) or (n_seeds, T).
    :param path: PNG file to write.
    :param x: column of the x axis (DataFrames only; it also labels the axis).
    :param y: column of the y axis (DataFrames only; it also labels the axis).
    :param title: figure title.
    :return: the written path.
    """
    if len(curves) == 0:
        raise ValueError("curves is empty: nothing to plot")
    stats = {name: _curve_stats(curve, x, y, name) for name, curve in curves.items()}

    figure = _new_figure((6.4, 4.8))
    axes = figure.add_subplot()
    for name, (steps, mean, std) in stats.items():
        (line,) = axes.plot(steps, mean, label=name)
        if np.any(std > 0):
            axes.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
    axes.set_xlabel(x.replace("_", " "))
    axes.set_ylabel(y.replace("_", " "))
    axes.grid(True, alpha=0.3)
    axes.legend(loc="best", fontsize=8)
    if title:
        axes.set_title(title)
    return _save(figure, path)


def _bin_columns(probabilities: np.ndarray, steps: np.ndarray, max_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Average consecutive rows into at most ``max_columns`` bins of (near) equal size; also return the bin edges in steps."""
    n_rows = len(probabilities)
    n_bins = min(n_rows, max_columns)
    edges = np.linspace(0, n_rows, n_bins + 1).round().astype(np.int64)
    sums = np.add.reduceat(probabilities, edges[:-1], axis=0)
    binned = sums / np.diff(edges)[:, None]
    # A bin spans from its first step to the next bin's first step; the last one ends one step spacing after the end.
    spacing = float(np.median(np.diff(steps))) if n_rows > 1 else 1.0
    step_edges = np.append(steps[edges[:-1]], steps[-1] + spacing)
    return binned, step_edges


def plot_bandit_heatmap(
    probabilities: np.ndarray | Sequence[Sequence[float]],
    path: str | os.PathLike,
    steps: np.ndarray | Sequence[float] | None = None,
    policy_labels: Sequence[str] | None = None,
    max_columns: int = 2000,
    title: str | None = None,
) -> Path:
    """
    The bandit's selection probabilities over the online stage (paper Fig. 6 / 12): one row per policy, online steps
    along x, colour = probability.

    :param probabilities: (T, K) probability of each of the K pool policies at each of T online steps.
    :param path: PNG file to write.
    :param steps: (T,) increasing online step of each row; ``None`` means 0 .. T - 1.
    :param policy_labels: (K,) names of the policies (y tick labels); ``None`` numbers them.
    :param max_columns: at most this many time columns are drawn; longer runs are split into that many consecutive
        bins of (near) equal length and each bin shows its mean probability.
    :param title: figure title.
    :return: the written path.
    """
    values = np.asarray(probabilities, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0 or values.shape[1] == 0:
        raise ValueError(f"probabilities must have shape (T >= 1, K >= 1), got {values.shape}")
    if not np.isfinite(values).all() or values.min() < -1e-6 or values.max() > 1 + 1e-6:
        raise ValueError("probabilities must be finite and in [0, 1]")
    n_steps, n_policies = values.shape
    if steps is None:
        step_values = np.arange(n_steps, dtype=np.float64)
    else:
        step_values = np.asarray(steps, dtype=np.float64)
        if step_values.shape != (n_steps,):
            raise ValueError(f"steps must have shape ({n_steps},), got {step_values.shape}")
        if not np.isfinite(step_values).all() or np.any(np.diff(step_values) <= 0):
            raise ValueError("steps must be finite and strictly increasing")
    if policy_labels is not None and len(policy_labels) != n_policies:
        raise ValueError(f"policy_labels must have one entry per policy ({n_policies}), got {len(policy_labels)}")
    if isinstance(max_columns, bool) or not isinstance(max_columns, int | np.integer) or max_columns < 1:
        raise ValueError(f"max_columns must be a positive integer, got {max_columns!r}")

    binned, step_edges = _bin_columns(values, step_values, int(max_columns))
    figure = _new_figure((8.0, max(2.4, 1.2 + 0.35 * n_policies)))
    axes = figure.add_subplot()
    mesh = axes.pcolormesh(step_edges, np.arange(n_policies + 1) - 0.5, binned.T, cmap="viridis", vmin=0.0, vmax=1.0)
    axes.set_yticks(np.arange(n_policies))
    axes.set_yticklabels(policy_labels if policy_labels is not None else [f"policy {k}" for k in range(n_policies)])
    axes.invert_yaxis()
    axes.set_xlabel("online steps")
    axes.set_ylabel("policy")
    figure.colorbar(mesh, ax=axes, label="probability")
    if title:
        axes.set_title(title)
    return _save(figure, path)
