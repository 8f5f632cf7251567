"""Diagnostic figures of runs and studies: arrays in, a matplotlib Figure out.

Pure functions with no display and no global pyplot state: each builds a `matplotlib.figure.Figure`
directly (rendered by Agg when saved), so they are safe in worker processes and tests.
`save_png` writes a figure atomically. The inputs are prepared by `orchestrator.diagnostics`.

Conventions: recall values are fractions in [0, 1] and are drawn as percentages; images are
H x W x 3 floats in [0, 1]; bird's-eye views take x/y in metres of the submap frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=False)  # no display anywhere; a user's own interactive backend is left alone

import numpy as np  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure, SubplotParams  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from orchestrator.util import atomic_write  # noqa: E402

HIT_COLOR = "tab:green"  # a retrieved submap within the positive radius
MISS_COLOR = "tab:red"
MAX_F1_COLOR = "tab:red"
QUERY_MARKER = "o"
DATABASE_MARKER = "^"
DPI = 100  # pixel size of a saved PNG = figsize * DPI (the tests check it)
PNG_COMPRESS_LEVEL = 1


def _figure(
    width: float,
    height: float,
    *,
    margins: tuple[float, float, float, float] | None = None,
    wspace: float = 0.25,
    hspace: float = 0.3,
) -> Figure:
    """A figure of `width` x `height` inches.

    `margins` = (left, right, bottom, top) in inches around the subplot grid, room for labels,
    titles and colour bars. Per-run figures set them by hand: constrained layout measured about half
    of the rendering time of a run's diagnostics. Without margins (the per-study figures, drawn once
    per study, with row labels of any length) constrained layout fits everything in.
    """
    if margins is None:
        return Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    left, right, bottom, top = margins
    params = SubplotParams(left=left / width, right=1 - right / width, bottom=bottom / height, top=1 - top / height,
                           wspace=wspace, hspace=hspace)
    return Figure(figsize=(width, height), dpi=DPI, subplotpars=params)


def save_png(fig: Figure, path: Path) -> Path:
    """Write `fig` as PNG to `path` atomically (orchestrator.util.atomic_write)."""
    # zlib level 1: half the encoding time of the default 6 for ~25% bigger files (measured on a run's PNGs)
    return atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=DPI,
                                                           pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL}))


# --------------------------------------------------------------------------- per run: metrics


def f1_scores(*, precision: np.ndarray, recall: np.ndarray) -> np.ndarray:
    """F1 = 2PR/(P+R) elementwise, 0 where P+R = 0 (DATA_AND_PROTOCOL.md section 3)."""
    p, r = np.asarray(precision, float), np.asarray(recall, float)
    denom = p + r
    return np.divide(2 * p * r, denom, out=np.zeros_like(denom), where=denom > 0)


def pr_curve_figure(
    *,
    precision: np.ndarray,
    recall: np.ndarray,
    thresholds: np.ndarray | None = None,
    average_precision: float | None = None,
    title: str = "Precision-recall at top-1",
) -> Figure:
    """PR curve of top-1 acceptance thresholds with the max-F1 point marked (a red star)."""
    p, r = np.asarray(precision, float), np.asarray(recall, float)
    if p.shape != r.shape or p.ndim != 1 or p.size == 0:
        raise ValueError(f"precision and recall must be equal-length non-empty 1-D arrays, got {p.shape=} {r.shape=}")
    fig = _figure(5.0, 4.2, margins=(0.75, 0.2, 0.55, 0.4))
    ax = fig.add_subplot()
    order = np.argsort(r, kind="stable")
    label = "PR curve" if average_precision is None else f"PR curve (AP {average_precision:.3f})"
    ax.plot(r[order], p[order], color="tab:blue", lw=1.6, label=label)
    f1 = f1_scores(precision=p, recall=r)
    best = int(np.argmax(f1))
    star = f"max F1 {f1[best]:.3f}"
    if thresholds is not None:
        star += f" @ sim {float(np.asarray(thresholds)[best]):.3f}"
    ax.plot([r[best]], [p[best]], marker="*", ms=14, ls="none", color=MAX_F1_COLOR, label=star, gid="max-f1")
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=9)
    ax.set_title(title)
    return fig


def recall_curve_figure(*, ns: np.ndarray, recall: np.ndarray, title: str = "Recall@N") -> Figure:
    """Recall@N (fractions) against N, drawn in percent."""
    n, rec = np.asarray(ns), np.asarray(recall, float)
    if n.shape != rec.shape or n.ndim != 1 or n.size == 0:
        raise ValueError(f"ns and recall must be equal-length non-empty 1-D arrays, got {n.shape=} {rec.shape=}")
    fig = _figure(5.0, 4.0, margins=(0.75, 0.2, 0.55, 0.4))
    ax = fig.add_subplot()
    ax.plot(n, 100 * rec, marker="o", ms=3, lw=1.6, color="tab:blue")
    for k in (1, 5, 20):
        hit = np.flatnonzero(n == k)
        if hit.size:
            ax.annotate(f"{100 * rec[hit[0]]:.1f}", (k, 100 * rec[hit[0]]), textcoords="offset points",
                        xytext=(3, 6), ha="left", fontsize=8)
    ax.set_xlabel("N (top-N retrieved submaps)")
    ax.set_ylabel("Recall@N (%)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(0.5, float(n.max()) + 0.5)
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    return fig


def similarity_matrix_figure(*, similarity: np.ndarray, title: str = "Image-point cloud cosine similarity") -> Figure:
    """Query x database cosine similarity (paper Fig. 12); rows and columns in trajectory order."""
    sim = np.asarray(similarity, float)
    if sim.ndim != 2 or sim.size == 0:
        raise ValueError(f"similarity must be a non-empty 2-D array, got {sim.shape=}")
    fig = _figure(5.4, 4.6, margins=(0.75, 0.3, 0.55, 0.4))
    ax = fig.add_subplot()
    # the data's own range: an untrained or poorly separated model spans a few hundredths of [-1, 1]
    lo, hi = float(sim.min()), float(sim.max())
    im = ax.imshow(sim, cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1e-6, aspect="auto",
                   interpolation="nearest")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    fig.colorbar(im, ax=ax, label="cosine similarity")
    ax.set_xlabel("database submap (index)")
    ax.set_ylabel("query image (index)")
    ax.set_title(title)
    return fig


# --------------------------------------------------------------------------- per run: saliency


def _check_images(images: Sequence[np.ndarray], maps: Sequence[np.ndarray], what: str) -> None:
    if len(images) == 0 or len(images) != len(maps):
        raise ValueError(f"need as many {what} as images (at least one), got {len(images)} images, {len(maps)} {what}")
    for img in images:
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images must be H x W x 3, got {img.shape}")


def _show_image(ax: Axes, image: np.ndarray) -> tuple[int, int]:
    h, w = image.shape[:2]
    ax.imshow(np.clip(image, 0, 1), extent=(0, w, h, 0), interpolation="bilinear")
    ax.set_xticks([])
    ax.set_yticks([])
    return h, w


def _image_rows(
    *, rows: int, aspect: float, image_width: float, colorbar: bool
) -> tuple[Figure, list[Axes], Axes | None]:
    """A column of `rows` image panels placed in inches (title room above each), optional colour bar."""
    left, gap, title_h, top, bottom = 0.1, 0.3, 0.3, 0.75, 0.1
    cbar_w, cbar_room = 0.18, 0.9  # bar, then its ticks and label
    image_h = image_width * aspect
    width = left + image_width + (gap + cbar_w + cbar_room if colorbar else 0.1)
    height = top + rows * (image_h + title_h) - title_h + bottom
    fig = Figure(figsize=(width, height), dpi=DPI)
    axes = []
    for i in range(rows):
        y = height - top - i * (image_h + title_h) - image_h
        axes.append(fig.add_axes((left / width, y / height, image_width / width, image_h / height)))
    cax = None
    if colorbar:
        span = rows * image_h + (rows - 1) * title_h
        cax = fig.add_axes(((left + image_width + gap) / width, bottom / height, cbar_w / width, span / height))
    return fig, axes, cax


def image_saliency_figure(
    *,
    images: Sequence[np.ndarray],
    saliency: Sequence[np.ndarray],
    titles: Sequence[str] | None = None,
    title: str = "Image saliency (aggregation weights)",
) -> Figure:
    """Panoramas with their token-grid saliency (h x w) upsampled bilinearly over the image."""
    _check_images(images, saliency, "saliency maps")
    rows = len(images)
    aspect = images[0].shape[0] / images[0].shape[1]
    fig, axes, cax = _image_rows(rows=rows, aspect=aspect, image_width=6.0, colorbar=True)
    im = None
    lo = min(float(np.min(s)) for s in saliency)
    hi = max(float(np.max(s)) for s in saliency)
    hi = hi if hi > lo else lo + 1e-6  # a constant map (saliency off or uniform) still draws
    for i, (ax, img, sal) in enumerate(zip(axes, images, saliency, strict=True)):
        h, w = _show_image(ax, img)
        # the extent stretches the token grid over the full image: bilinear = the back-projection
        im = ax.imshow(np.asarray(sal, float), extent=(0, w, h, 0), cmap="jet", alpha=0.45, vmin=lo, vmax=hi,
                       interpolation="bilinear")
        ax.set_title(titles[i] if titles else f"query {i}", fontsize=9)
    fig.colorbar(im, cax=cax, label="saliency weight")
    fig.suptitle(title, y=1 - 0.12 / fig.get_figheight(), va="top")
    return fig


def _bev(ax: Axes, points: np.ndarray, *, extent: float | None) -> None:
    ax.scatter(points[:, 0], points[:, 1], s=1.0, c="0.55", linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    if extent is not None:
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _extent(points: Sequence[np.ndarray]) -> float:
    # one common square view so that panels compare; 98th percentile ignores far outliers
    r = max(float(np.percentile(np.abs(p[:, :2]), 98)) for p in points if len(p))
    return max(r, 1.0)


def _bev_row(*, cols: int, panel: float, colorbar: bool) -> tuple[Figure, list[Axes], Axes | None]:
    """A row of `cols` square bird's-eye panels placed in inches, room for axis labels, optional colour bar."""
    left, gap, top, bottom = 0.7, 0.8, 0.75, 0.55  # gap holds the next panel's y ticks and label
    cbar_gap, cbar_w, cbar_room = 0.25, 0.18, 0.95
    width = left + cols * panel + (cols - 1) * gap + (cbar_gap + cbar_w + cbar_room if colorbar else 0.2)
    height = top + panel + bottom
    fig = Figure(figsize=(width, height), dpi=DPI)
    axes = [fig.add_axes(((left + i * (panel + gap)) / width, bottom / height, panel / width, panel / height))
            for i in range(cols)]
    cax = None
    if colorbar:
        x = left + cols * panel + (cols - 1) * gap + cbar_gap
        cax = fig.add_axes((x / width, bottom / height, cbar_w / width, panel / height))
    return fig, axes, cax


def point_saliency_figure(
    *,
    points: Sequence[np.ndarray],
    centers: Sequence[np.ndarray],
    saliency: Sequence[np.ndarray],
    titles: Sequence[str] | None = None,
    title: str = "Point saliency (bird's-eye view)",
) -> Figure:
    """Submaps from above: all points grey, token centres coloured by their saliency weight."""
    if not (len(points) == len(centers) == len(saliency)) or len(points) == 0:
        raise ValueError("points, centers and saliency need the same (non-zero) length")
    cols = len(points)
    fig, axes, cax = _bev_row(cols=cols, panel=3.0, colorbar=True)
    lo = min(float(np.min(s)) for s in saliency)
    hi = max(float(np.max(s)) for s in saliency)
    hi = hi if hi > lo else lo + 1e-6
    ext = _extent(points)
    sc = None
    for i, (ax, pts, ctr, sal) in enumerate(zip(axes, points, centers, saliency, strict=True)):
        _bev(ax, pts, extent=ext)
        sc = ax.scatter(ctr[:, 0], ctr[:, 1], c=np.asarray(sal, float), cmap="jet", vmin=lo, vmax=hi, s=14,
                        edgecolors="k", linewidths=0.2)
        ax.set_title(titles[i] if titles else f"submap {i}", fontsize=9)
    fig.colorbar(sc, cax=cax, label="saliency weight")
    fig.suptitle(title, y=1 - 0.12 / fig.get_figheight(), va="top")
    return fig


# --------------------------------------------------------------------------- per run: NetVLAD clusters


def cluster_colors(clusters: int) -> np.ndarray:
    """K distinct RGBA colours; for K > 20 the hue wheel is stepped so neighbours differ strongly."""
    if clusters < 1:
        raise ValueError(f"clusters must be >= 1, got {clusters=}")
    if clusters <= 20:
        return colormaps["tab20"](np.arange(clusters) % 20)
    step = 7 if clusters % 7 else 5  # a stride co-prime with K permutes the wheel
    hues = (np.arange(clusters) * step % clusters) / clusters
    return colormaps["hsv"](hues)


def image_clusters_figure(
    *,
    images: Sequence[np.ndarray],
    assignment: Sequence[np.ndarray],
    clusters: int,
    titles: Sequence[str] | None = None,
    title: str = "NetVLAD cluster of each image patch (argmax)",
) -> Figure:
    """Each patch painted with the colour of its argmax NetVLAD cluster (paper Fig. 10)."""
    _check_images(images, assignment, "assignment grids")
    colors = cluster_colors(clusters)
    rows = len(images)
    aspect = images[0].shape[0] / images[0].shape[1]
    fig, axes, _ = _image_rows(rows=rows, aspect=aspect, image_width=6.0, colorbar=False)
    for i, (ax, img, grid) in enumerate(zip(axes, images, assignment, strict=True)):
        h, w = _show_image(ax, img)
        paint = colors[np.asarray(grid, int)][..., :3]  # (h, w, 3)
        ax.imshow(paint, extent=(0, w, h, 0), alpha=0.5, interpolation="nearest")
        used = len(np.unique(grid))
        ax.set_title((titles[i] if titles else f"query {i}") + f"  ({used} of {clusters} clusters used)", fontsize=9)
    fig.suptitle(title, y=1 - 0.12 / fig.get_figheight(), va="top")
    return fig


def point_clusters_figure(
    *,
    points: Sequence[np.ndarray],
    centers: Sequence[np.ndarray],
    assignment: Sequence[np.ndarray],
    clusters: int,
    titles: Sequence[str] | None = None,
    title: str = "NetVLAD cluster of each point token (argmax)",
) -> Figure:
    """Token centres from above coloured by their argmax NetVLAD cluster."""
    if not (len(points) == len(centers) == len(assignment)) or len(points) == 0:
        raise ValueError("points, centers and assignment need the same (non-zero) length")
    colors = cluster_colors(clusters)
    cols = len(points)
    fig, axes, _ = _bev_row(cols=cols, panel=3.0, colorbar=False)
    ext = _extent(points)
    for i, (ax, pts, ctr, lab) in enumerate(zip(axes, points, centers, assignment, strict=True)):
        _bev(ax, pts, extent=ext)
        lab = np.asarray(lab, int)
        ax.scatter(ctr[:, 0], ctr[:, 1], c=colors[lab], s=14, edgecolors="k", linewidths=0.2)
        used = len(np.unique(lab))
        ax.set_title((titles[i] if titles else f"submap {i}") + f"  ({used}/{clusters} clusters)", fontsize=9)
    fig.suptitle(title, y=1 - 0.12 / fig.get_figheight(), va="top")
    return fig


# --------------------------------------------------------------------------- per run: retrieval, embedding


def retrieval_figure(
    *,
    query_image: np.ndarray,
    candidates: Sequence[np.ndarray],
    similarities: Sequence[float],
    distances: Sequence[float],
    positive_radius: float,
    title: str = "Query and its top-5 submaps",
) -> Figure:
    """A query panorama above its top-k submaps (bird's-eye), framed green within the radius, red beyond."""
    k = len(candidates)
    if k == 0 or not (k == len(similarities) == len(distances)):
        raise ValueError(f"need >= 1 candidate with a similarity and a distance each, got {k}, "
                         f"{len(similarities)}, {len(distances)}")
    fig = _figure(0.2 + 2.1 * k, 5.7, margins=(0.1, 0.1, 0.1, 0.35), wspace=0.12, hspace=0.25)
    grid = fig.add_gridspec(2, k, height_ratios=[1.5, 1.0])
    qax = fig.add_subplot(grid[0, :])
    _show_image(qax, query_image)
    qax.set_title(title, fontsize=10)
    ext = _extent(candidates)
    for i, (pts, sim, dist) in enumerate(zip(candidates, similarities, distances, strict=True)):
        ax = fig.add_subplot(grid[1, i])
        ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c="0.2", linewidths=0, rasterized=True)
        ax.set_aspect("equal")
        ax.set_xlim(-ext, ext)
        ax.set_ylim(-ext, ext)
        ax.set_xticks([])
        ax.set_yticks([])
        color = HIT_COLOR if dist <= positive_radius else MISS_COLOR
        for spine in ax.spines.values():
            spine.set_edgecolor(color)
            spine.set_linewidth(3.5)
        where = f"{dist:.1f} m" if dist < 1e4 else f"{dist / 1000:.0f} km"  # another sequence is far away
        ax.set_title(f"#{i + 1}  sim {sim:.3f}\n{where}", fontsize=9, color=color)
    return fig


def embedding_figure(
    *,
    coords: np.ndarray,
    is_query: np.ndarray,
    trajectory_position: np.ndarray,
    method: str = "t-SNE",
) -> Figure:
    """2-D embedding of query (circles) and database (triangles) descriptors, coloured by place."""
    xy, q = np.asarray(coords, float), np.asarray(is_query, bool)
    pos = np.asarray(trajectory_position, float)
    if xy.ndim != 2 or xy.shape[1] != 2 or not (len(xy) == len(q) == len(pos)) or len(xy) == 0:
        raise ValueError(f"coords must be (n, 2) with n labels each, got {xy.shape=} {q.shape=} {pos.shape=}")
    fig = _figure(5.6, 4.6, margins=(0.7, 0.3, 0.55, 0.4))
    ax = fig.add_subplot()
    norm = matplotlib.colors.Normalize(vmin=float(pos.min()), vmax=float(max(pos.max(), pos.min() + 1e-6)))
    sc = None
    for mask, marker, label in ((~q, DATABASE_MARKER, "database (point cloud)"), (q, QUERY_MARKER, "query (image)")):
        if mask.any():
            sc = ax.scatter(xy[mask, 0], xy[mask, 1], c=pos[mask], cmap="viridis", norm=norm, marker=marker, s=18,
                            edgecolors="k", linewidths=0.2, label=label)
    fig.colorbar(sc, ax=ax, label="position along trajectory (m)")
    ax.set_xlabel(f"{method} 1")
    ax.set_ylabel(f"{method} 2")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{method} of query and database descriptors")
    return fig


# --------------------------------------------------------------------------- per study


def study_metrics_figure(
    *,
    rows: Sequence[str],
    metrics: Sequence[str],
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    baseline: str | None = None,
    title: str = "Ablation rows",
) -> Figure:
    """One bar panel per metric, a bar per row with its interval [low, high] as error bar.

    `values`, `low`, `high` are (rows, metrics); NaN marks a missing value (drawn as no bar).
    """
    v, lo, hi = (np.asarray(a, float) for a in (values, low, high))
    shape = (len(rows), len(metrics))
    if not (v.shape == lo.shape == hi.shape == shape) or 0 in shape:
        raise ValueError(f"values/low/high must all be (rows, metrics) = {shape}, got {v.shape}, {lo.shape}, {hi.shape}")
    m = len(metrics)
    fig = _figure(max(3.2 * m, 0.7 + 0.45 * len(rows) * m), 4.4)
    axes = fig.subplots(1, m, squeeze=False)[0]
    x = np.arange(len(rows))
    colors = ["tab:gray" if r == baseline else "tab:blue" for r in rows]
    for j, (ax, name) in enumerate(zip(axes, metrics, strict=True)):
        err = np.vstack([np.clip(v[:, j] - lo[:, j], 0, None), np.clip(hi[:, j] - v[:, j], 0, None)])
        ax.bar(x, np.nan_to_num(v[:, j]), color=colors, yerr=np.nan_to_num(err), capsize=3,
               error_kw={"elinewidth": 1, "ecolor": "k"})
        ax.set_xticks(x, rows, rotation=45, ha="right", fontsize=8)
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(name)
        ax.set_xlabel("row")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title + ("" if baseline is None else f" (grey: baseline {baseline!r}); error bars: interval"))
    return fig


def study_recall_figure(
    *, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], baseline: str | None = None, title: str = "Recall@N per row"
) -> Figure:
    """Recall@N of every row on one axes; {row: (ns, recall fractions)}."""
    if not curves:
        raise ValueError("curves is empty: need at least one row")
    fig = _figure(6.0, 4.4)
    ax = fig.add_subplot()
    cmap = colormaps["tab10"] if len(curves) <= 10 else colormaps["tab20"]
    for i, (row, (ns, rec)) in enumerate(curves.items()):
        is_base = row == baseline
        ax.plot(np.asarray(ns), 100 * np.asarray(rec, float), lw=2.4 if is_base else 1.4, marker="o", ms=3,
                ls="--" if is_base else "-", color=cmap(i % cmap.N), label=row + (" (baseline)" if is_base else ""))
    ax.set_xlabel("N (top-N retrieved submaps)")
    ax.set_ylabel("Recall@N (%)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right", ncols=2 if len(curves) > 6 else 1)
    ax.set_title(title)
    return fig
