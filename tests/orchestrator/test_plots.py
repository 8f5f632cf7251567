"""The diagnostic figures: labels, non-empty artists, the marked points and colours, PNG output."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.container import BarContainer
from matplotlib.image import AxesImage, imread

from orchestrator import plots


def _rng() -> np.random.Generator:
    return np.random.default_rng(7)


def _images(n: int, h: int = 32, w: int = 64) -> list[np.ndarray]:
    return [_rng().uniform(0, 1, (h, w, 3)) for _ in range(n)]


def _submaps(n: int, *, groups: int = 20) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = _rng()
    pts = [rng.uniform(-25, 25, (400, 3)) for _ in range(n)]
    ctr = [rng.uniform(-25, 25, (groups, 3)) for _ in range(n)]
    return pts, ctr


def _axes_images(ax) -> list[AxesImage]:
    return [a for a in ax.get_children() if isinstance(a, AxesImage)]


# ----------------------------------------------------------------------------- per run


def test_pr_curve_marks_the_max_f1_point() -> None:
    # F1 by hand: 2PR/(P+R) = 0.333, 0.686, 0.667 -> the middle point is the max
    precision = np.array([1.0, 0.8, 0.5])
    recall = np.array([0.2, 0.6, 1.0])
    fig = plots.pr_curve_figure(precision=precision, recall=recall, thresholds=np.array([0.9, 0.7, 0.1]),
                                average_precision=0.75)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "Recall" and ax.get_ylabel() == "Precision" and ax.get_title()
    star = [ln for ln in ax.get_lines() if ln.get_gid() == "max-f1"]
    assert len(star) == 1
    assert star[0].get_xdata()[0] == pytest.approx(0.6) and star[0].get_ydata()[0] == pytest.approx(0.8)
    curve = [ln for ln in ax.get_lines() if ln.get_gid() != "max-f1"][0]
    assert len(curve.get_xdata()) == 3
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("0.686" in t and "0.700" in t for t in labels)  # F1 and its threshold
    assert any("AP 0.750" in t for t in labels)


def test_f1_scores_are_zero_where_precision_and_recall_are() -> None:
    f1 = plots.f1_scores(precision=np.array([0.0, 0.5]), recall=np.array([0.0, 0.5]))
    assert f1[0] == 0.0 and f1[1] == pytest.approx(0.5)


def test_recall_curve_draws_percent() -> None:
    ns = np.arange(1, 26)
    rec = np.linspace(0.1, 0.9, 25)
    fig = plots.recall_curve_figure(ns=ns, recall=rec)
    ax = fig.axes[0]
    assert "N" in ax.get_xlabel() and ax.get_ylabel() == "Recall@N (%)"
    line = ax.get_lines()[0]
    np.testing.assert_allclose(line.get_ydata(), 100 * rec)
    np.testing.assert_array_equal(line.get_xdata(), ns)


def test_similarity_matrix_shows_every_cell() -> None:
    sim = _rng().uniform(-1, 1, (12, 17))
    fig = plots.similarity_matrix_figure(similarity=sim)
    ax = fig.axes[0]
    (im,) = _axes_images(ax)
    assert im.get_array().shape == (12, 17)
    assert "query" in ax.get_ylabel() and "database" in ax.get_xlabel()
    assert fig.axes[1].get_ylabel() == "cosine similarity"  # the colour bar


def test_image_saliency_overlays_the_grid_over_the_whole_image() -> None:
    images = _images(2)
    sal = [_rng().uniform(0.5, 1.5, (4, 8)) for _ in images]
    fig = plots.image_saliency_figure(images=images, saliency=sal, titles=["a", "b"])
    panels = [ax for ax in fig.axes if _axes_images(ax)]
    assert len(panels) == 2
    for ax, s in zip(panels, sal, strict=True):
        base, overlay = _axes_images(ax)
        assert base.get_array().shape == (32, 64, 3)
        assert overlay.get_array().shape == s.shape
        assert overlay.get_extent() == base.get_extent() == [0, 64, 32, 0]  # upsampled over the full image
    assert [ax.get_title() for ax in panels] == ["a", "b"]
    assert any(ax.get_ylabel() == "saliency weight" for ax in fig.axes)


def test_image_saliency_accepts_a_constant_map(tmp_path) -> None:
    # saliency with uniform attention is exactly 1 everywhere: it must still draw
    fig = plots.image_saliency_figure(images=_images(1), saliency=[np.ones((4, 8))])
    assert imread(plots.save_png(fig, tmp_path / "s.png")).shape[0] > 0


def test_point_saliency_colours_each_centre() -> None:
    pts, ctr = _submaps(2)
    sal = [_rng().uniform(0, 2, 20) for _ in pts]
    fig = plots.point_saliency_figure(points=pts, centers=ctr, saliency=sal)
    panels = [ax for ax in fig.axes if ax.get_xlabel() == "x (m)"]
    assert len(panels) == 2 and all(ax.get_ylabel() == "y (m)" for ax in panels)
    for ax, s in zip(panels, sal, strict=True):
        background, tokens = ax.collections
        assert len(background.get_offsets()) == 400
        np.testing.assert_allclose(tokens.get_array(), s)


def test_cluster_colours_are_distinct() -> None:
    for k in (8, 20, 64):
        colors = plots.cluster_colors(k)
        assert len({tuple(np.round(c, 6)) for c in colors}) == k
    with pytest.raises(ValueError):
        plots.cluster_colors(0)


def test_image_clusters_paint_each_patch_with_its_cluster_colour() -> None:
    grid = np.arange(32).reshape(4, 8) % 8
    fig = plots.image_clusters_figure(images=_images(1), assignment=[grid], clusters=8)
    ax = fig.axes[0]
    _, paint = _axes_images(ax)
    np.testing.assert_allclose(paint.get_array()[..., :3], plots.cluster_colors(8)[grid][..., :3])
    assert "8 of 8 clusters" in ax.get_title()


def test_point_clusters_colour_each_centre_by_cluster() -> None:
    pts, ctr = _submaps(1)
    lab = np.arange(20) % 5
    fig = plots.point_clusters_figure(points=pts, centers=ctr, assignment=[lab], clusters=5)
    ax = fig.axes[0]
    tokens = ax.collections[1]
    np.testing.assert_allclose(tokens.get_facecolors(), plots.cluster_colors(5)[lab])


def test_retrieval_frames_green_within_radius_and_red_beyond() -> None:
    pts, _ = _submaps(5)
    distances = [3.0, 20.0, 20.5, 150.0, 0.0]  # 20.0 is a positive: the radius is inclusive
    fig = plots.retrieval_figure(query_image=_images(1)[0], candidates=pts, similarities=[0.9, 0.8, 0.7, 0.6, 0.5],
                                 distances=distances, positive_radius=20.0)
    query_ax, *cand_axes = fig.axes
    assert _axes_images(query_ax)
    assert len(cand_axes) == 5
    for ax, d in zip(cand_axes, distances, strict=True):
        want = to_rgba(plots.HIT_COLOR if d <= 20.0 else plots.MISS_COLOR)
        assert all(sp.get_edgecolor() == want for sp in ax.spines.values())
        assert f"{d:.1f} m" in ax.get_title() and "sim" in ax.get_title()
        assert len(ax.collections[0].get_offsets()) == 400


def test_embedding_uses_one_marker_per_modality() -> None:
    coords = _rng().normal(size=(30, 2))
    is_query = np.arange(30) < 12
    fig = plots.embedding_figure(coords=coords, is_query=is_query, trajectory_position=np.linspace(0, 300, 30))
    ax = fig.axes[0]
    sizes = sorted(len(c.get_offsets()) for c in ax.collections)
    assert sizes == [12, 18]
    assert ax.get_xlabel() == "t-SNE 1" and ax.get_ylabel() == "t-SNE 2"
    assert fig.axes[1].get_ylabel() == "position along trajectory (m)"
    assert {t.get_text() for t in ax.get_legend().get_texts()} == {"query (image)", "database (point cloud)"}


# ----------------------------------------------------------------------------- per study


def test_study_metrics_bars_and_intervals() -> None:
    rows = ["none", "attn", "attn+euc"]
    metrics = ["R@1", "max F1"]
    values = np.array([[60.0, 0.7], [65.0, 0.75], [np.nan, 0.8]])
    low, high = values - 2, values + 3
    fig = plots.study_metrics_figure(rows=rows, metrics=metrics, values=values, low=low, high=high, baseline="none")
    assert [ax.get_title() for ax in fig.axes] == metrics
    for j, ax in enumerate(fig.axes):
        heights = [p.get_height() for p in ax.patches]
        np.testing.assert_allclose(heights, np.nan_to_num(values[:, j]))
        assert [t.get_text() for t in ax.get_xticklabels()] == rows
        (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
        (errbar,) = bars.errorbar.lines[2]  # the vertical error segments
        segs = errbar.get_segments()
        assert segs[1][0][1] == pytest.approx(low[1, j]) and segs[1][1][1] == pytest.approx(high[1, j])
    assert fig.axes[0].patches[0].get_facecolor() == to_rgba("tab:gray")  # the baseline stands out
    with pytest.raises(ValueError):
        plots.study_metrics_figure(rows=rows, metrics=metrics, values=values[:2], low=low, high=high)


def test_study_recall_one_line_per_row() -> None:
    ns = np.arange(1, 26)
    curves = {"none": (ns, np.linspace(0.3, 0.8, 25)), "attn": (ns, np.linspace(0.4, 0.9, 25))}
    fig = plots.study_recall_figure(curves=curves, baseline="none")
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 2
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), 100 * curves["attn"][1])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["none (baseline)", "attn"]
    assert ax.get_ylabel() == "Recall@N (%)"


# ----------------------------------------------------------------------------- output

@pytest.mark.parametrize("width,height", [(5.0, 4.0), (7.3, 2.1)])
def test_save_png_writes_a_decodable_png_of_the_figure_size(tmp_path, width: float, height: float) -> None:
    fig = plots.recall_curve_figure(ns=np.arange(1, 6), recall=np.linspace(0.2, 1, 5))
    fig.set_size_inches(width, height)
    path = plots.save_png(fig, tmp_path / "sub" / "recall.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = imread(path)
    assert pixels.shape[:2] == (round(height * plots.DPI), round(width * plots.DPI))
    assert pixels[..., :3].std() > 0.01  # not a blank canvas
    assert [p.name for p in path.parent.iterdir()] == ["recall.png"]  # no temp file left behind


def test_save_png_replaces_an_existing_file(tmp_path) -> None:
    path = tmp_path / "x.png"
    path.write_bytes(b"old")
    plots.save_png(plots.similarity_matrix_figure(similarity=np.eye(3)), path)
    assert imread(path).shape[2] in (3, 4)


@pytest.mark.parametrize(
    "call",
    [
        lambda: plots.pr_curve_figure(precision=np.ones(3), recall=np.ones(2)),
        lambda: plots.recall_curve_figure(ns=np.arange(3), recall=np.ones(4)),
        lambda: plots.similarity_matrix_figure(similarity=np.ones(3)),
        lambda: plots.image_saliency_figure(images=_images(2), saliency=[np.ones((4, 8))]),
        lambda: plots.retrieval_figure(query_image=_images(1)[0], candidates=[], similarities=[], distances=[],
                                       positive_radius=20),
        lambda: plots.embedding_figure(coords=np.ones((3, 3)), is_query=np.ones(3, bool), trajectory_position=np.ones(3)),
        lambda: plots.study_recall_figure(curves={}),
    ],
)
def test_bad_inputs_are_value_errors(call) -> None:
    with pytest.raises(ValueError):
        call()
