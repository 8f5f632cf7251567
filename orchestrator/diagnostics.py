"""Diagnostic PNGs of a trained run and of a study: computes the inputs of `orchestrator.plots`.

Called once at the end of a run by `orchestrator.runner.write_diagnostics` (test split, best
checkpoint, the descriptors and retrieval that evaluation already computed); the runner logs the
PNGs under the run's `plots/` artifacts. Direct use::

    from orchestrator.diagnostics import write_run_diagnostics
    paths = write_run_diagnostics(
        model=model,                      # SaliencyI2PLoc, any device; left in the mode it came in
        split=datasets.val,               # EvalSplit whose descriptors these are
        query_descriptors=q,              # (Q, D) float array, L2-normalised, in split.queries order
        database_descriptors=d,           # (M, D) float array, in split.database order
        query_positions=qp,               # (Q, 2) planar metres (the items' "position")
        database_positions=dp,            # (M, 2)
        positive_radius=cfg.eval.positive_radius,
        out_dir=run_dir / "plots",
    )                                     # -> {"pr_curve": Path, "recall_curve": Path, ...}

It re-runs the model only on `num_examples` queries and their submaps (saliency, NetVLAD
assignment, retrieval examples); everything else comes from the descriptors. Files written
(atomically): pr_curve.png, recall_curve.png, similarity_matrix.png, image_saliency.png (when the
model has saliency), point_saliency.png (idem), image_clusters.png, point_clusters.png,
retrieval_<k>.png per example, embedding_tsne.png (and embedding_umap.png when umap is installed).

For the study engineer: `write_study_plots(...)` writes study_metrics.png and study_recall.png for
the parent run from the report's per-row values and intervals.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from orchestrator import evaluate, plots
from orchestrator.data import datasets

if TYPE_CHECKING:  # for types only: the caller already holds a model
    from models.i2ploc import SaliencyI2PLoc

log = logging.getLogger(__name__)

# The dataset's image normalisation, undone to show a panorama.
IMAGE_MEAN = np.asarray(datasets.IMAGE_MEAN)
IMAGE_STD = np.asarray(datasets.IMAGE_STD)
# An evaluation split of several sequences shifts each sequence far east (datasets.SEQUENCE_SEPARATION_M):
# steps longer than this are sequence boundaries and add nothing to the arc length.
MAX_TRAJECTORY_STEP_M = 1000.0
RECALL_CURVE_MAX_N = 25  # Recall@N curve up to this N (or the database size)
TOP_K_EXAMPLES = 5
MAX_MATRIX_SIDE = 400  # the similarity matrix is strided down beyond this many rows/columns
MAX_EMBEDDED = 1500  # t-SNE is O(n log n) but slow in absolute terms: stride beyond this many points
TSNE_ITERATIONS = 500


# --------------------------------------------------------------------------- small pure helpers


def planar_distances(*, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, 2), (M, 2) -> (Q, M) Euclidean distances in metres."""
    q, d = np.asarray(queries, float), np.asarray(database, float)
    return np.sqrt(((q[:, None, :] - d[None, :, :]) ** 2).sum(-1))


def trajectory_position(*, positions: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """Arc length (m) along `trajectory` (ordered (T, 2)) of the trajectory point nearest each position."""
    traj = np.asarray(trajectory, float)
    steps = np.linalg.norm(np.diff(traj, axis=0), axis=1)
    steps[steps > MAX_TRAJECTORY_STEP_M] = 0.0
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    nearest = planar_distances(queries=positions, database=traj).argmin(axis=1)
    return arc[nearest]


def embed_2d(*, descriptors: np.ndarray, method: Literal["tsne", "umap"], seed: int) -> np.ndarray:
    """(n, D) -> (n, 2) with t-SNE (scikit-learn) or UMAP (only when the umap package is installed)."""
    x = np.asarray(descriptors, np.float32)
    if method == "umap":
        import umap  # optional dependency, checked by the caller

        return umap.UMAP(n_components=2, random_state=seed).fit_transform(x)
    # imported only here: scikit-learn (with scipy.stats) takes ~1.5 s to load; threadpoolctl comes with it
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    # perplexity must stay below n; ~n/3 keeps tiny evaluation sets meaningful
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3)))
    # One OpenMP thread: at <= MAX_EMBEDDED points the parallel Barnes-Hut gradient gains nothing, and
    # on a busy 2-core machine two threads measured 0.6 s -> 18 s for a tiny run's ~60 descriptors.
    with threadpool_limits(limits=1, user_api="openmp"):
        # 500 iterations (250 of them early exaggeration) instead of 1000: the layout of a few hundred
        # descriptors is settled by then, and the fit is the costliest part after importing scikit-learn
        return TSNE(n_components=2, perplexity=perplexity, init="pca", max_iter=TSNE_ITERATIONS,
                    random_state=seed).fit_transform(x)


def example_indices(*, count: int, total: int) -> list[int]:
    """`count` query indices spread evenly over the split (deterministic)."""
    if total <= 0:
        return []
    return sorted({int(i) for i in np.linspace(0, total - 1, num=min(count, total)).round()})


# --------------------------------------------------------------------------- model outputs -> plot inputs


def denormalize_image(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """(3, H, W) normalised -> (H, W, 3) in [0, 1]."""
    x = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    return np.clip(x.transpose(1, 2, 0) * IMAGE_STD + IMAGE_MEAN, 0, 1)


def token_grid(values: np.ndarray, *, grid: tuple[int, int]) -> np.ndarray:
    """Per-token values (N,) -> (h, w); a leading class token (N = h*w + 1) is dropped."""
    h, w = grid
    v = np.asarray(values)
    if v.shape[0] == h * w + 1:
        v = v[1:]
    if v.shape[0] != h * w:
        raise ValueError(f"{v.shape[0]} tokens do not fit the {h}x{w} grid")
    return v.reshape(h, w)


def point_tokens(values: np.ndarray, *, groups: int) -> np.ndarray:
    """Per-token values of the point tower (G or G + 1 with a leading class token) -> (G,)."""
    v = np.asarray(values)
    if v.shape[0] == groups + 1:
        v = v[1:]
    if v.shape[0] != groups:
        raise ValueError(f"{v.shape[0]} point tokens for {groups} groups")
    return v


def submap_points(neighborhoods: torch.Tensor, centers: torch.Tensor) -> np.ndarray:
    """Grouped submap (G, k, 3) centred groups + (G, 3) centres -> (G*k, 3) points in the submap frame."""
    pts = (neighborhoods + centers[:, None, :]).reshape(-1, 3)
    return pts.detach().cpu().numpy()


def _stack(items: Sequence[Mapping[str, Any]], key: str, device: torch.device) -> torch.Tensor:
    return torch.stack([torch.as_tensor(it[key]) for it in items]).to(device)


def _device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


# --------------------------------------------------------------------------- entry points


def write_run_diagnostics(
    *,
    model: SaliencyI2PLoc,
    split: datasets.EvalSplit,
    query_descriptors: np.ndarray,
    database_descriptors: np.ndarray,
    query_positions: np.ndarray,
    database_positions: np.ndarray,
    out_dir: Path,
    positive_radius: float = 20.0,
    no_positive: Literal["exclude", "fail"] = "exclude",
    num_examples: int = 3,
    embedding: bool = True,
    seed: int = 0,
    evaluated: evaluate.DirectionResult | None = None,
) -> dict[str, Path]:
    """Write every per-run PNG into `out_dir`; returns {plot name: path}. See the module docstring.

    `evaluated`: the 2D->3D evaluation already made of these descriptors (`EvalResult.image_to_points`);
    its first-positive ranks and PR curve are drawn as they are and only the example queries are
    ranked again, instead of the whole split. `num_examples=0` and `embedding=False` leave only the
    plots made from the descriptors (PR, Recall@N, similarity matrix).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    qd, dd = np.asarray(query_descriptors, np.float32), np.asarray(database_descriptors, np.float32)
    qp, dp = np.asarray(query_positions, float), np.asarray(database_positions, float)
    if len(qd) != len(qp) or len(dd) != len(dp) or len(qd) == 0 or len(dd) == 0:
        raise ValueError(f"descriptors and positions disagree or are empty: {qd.shape=} {qp.shape=} {dd.shape=} {dp.shape=}")
    written: dict[str, Path] = {}

    def save(name: str, fig: plots.Figure) -> None:
        written[name] = plots.save_png(fig, out_dir / f"{name}.png")

    # The protocol's own functions (orchestrator.evaluate): same ranking, ties and PR definition as the metrics.
    if evaluated is None:
        evaluated = evaluate.evaluate_direction(query_descriptors=qd, query_positions=qp, database_descriptors=dd,
                                                database_positions=dp, radius=positive_radius, recall_ns=(1,),
                                                no_positive=no_positive)
    ranks, curve = evaluated.records.first_positive_rank, evaluated.pr
    if len(ranks) != len(qd):
        raise ValueError(f"the evaluation has {len(ranks)} queries, the descriptors {len(qd)}")
    # the first-positive rank is exact at any depth, so the curve needs no deeper retrieval
    ns = np.arange(1, min(RECALL_CURVE_MAX_N, len(dd)) + 1)
    recall = evaluate.recall_at(first_positive_rank=ranks, ns=ns, no_positive=no_positive)
    save("recall_curve", plots.recall_curve_figure(
        ns=ns, recall=np.array([recall[int(n)] for n in ns]), title=f"Recall@N ({split.name}, 2D->3D)"))

    # without the (recall 0, precision 1) anchor so that precision/recall/thresholds align
    save("pr_curve", plots.pr_curve_figure(
        precision=curve.precision[1:], recall=curve.recall[1:], thresholds=curve.thresholds,
        average_precision=evaluate.average_precision(curve), title=f"Precision-recall at top-1 ({split.name}, 2D->3D)"))

    # strided so that a big evaluation set stays a readable (and cheap) picture
    qs = max(1, -(-len(qd) // MAX_MATRIX_SIDE))
    ds = max(1, -(-len(dd) // MAX_MATRIX_SIDE))
    save("similarity_matrix", plots.similarity_matrix_figure(
        similarity=qd[::qs] @ dd[::ds].T, title=f"Image-point cloud cosine similarity ({split.name})"))

    examples = example_indices(count=num_examples, total=len(qd))
    if examples:
        # only the examples' top-k is needed: (E x M) similarities, not the split's (Q x M)
        ret = evaluate.retrieve(queries=qd[examples], database=dd, k=TOP_K_EXAMPLES,
                                positives=[np.zeros(0, np.int64)] * len(examples))
        written.update(_model_figures(model=model, split=split, examples=examples, top_indices=ret.top_indices,
                                      top_similarities=ret.top_similarities, query_positions=qp,
                                      database_positions=dp, positive_radius=positive_radius, out_dir=out_dir))

    if embedding:
        written.update(_embedding_figures(qd=qd, dd=dd, qp=qp, dp=dp, seed=seed, out_dir=out_dir))
    log.info("diagnostics: %d plots in %.2f s -> %s", len(written), time.perf_counter() - t0, out_dir)
    return written


@torch.no_grad()
def _model_figures(
    *,
    model: SaliencyI2PLoc,
    split: datasets.EvalSplit,
    examples: list[int],
    top_indices: np.ndarray,
    top_similarities: np.ndarray,
    query_positions: np.ndarray,
    database_positions: np.ndarray,
    positive_radius: float,
    out_dir: Path,
) -> dict[str, Path]:
    dist = planar_distances(queries=query_positions[examples], database=database_positions)  # (E, M)
    device = _device(model)
    was_training = model.training
    model.eval()
    try:
        q_items = [split.queries[i] for i in examples]
        img_out = model.encode_image(_stack(q_items, "image", device))
        # each example query's own place: the nearest database submap
        places = [int(row.argmin()) for row in dist]
        d_items = [split.database[j] for j in places]
        pt_out = model.encode_points(_stack(d_items, "neighborhoods", device), _stack(d_items, "centers", device))
    finally:
        model.train(was_training)

    images = [denormalize_image(it["image"]) for it in q_items]
    titles = [f"query {i}" for i in examples]
    grid = img_out.grid
    if grid is None:
        raise ValueError("the image tower returned no token grid")
    clusters = img_out.assignment.shape[-1]
    out: dict[str, Path] = {}

    def save(name: str, fig: plots.Figure) -> None:
        out[name] = plots.save_png(fig, out_dir / f"{name}.png")

    if img_out.saliency is not None:
        sal = img_out.saliency.float().cpu().numpy()
        save("image_saliency", plots.image_saliency_figure(
            images=images, saliency=[token_grid(s, grid=grid) for s in sal], titles=titles))
    else:
        log.info("diagnostics: the model has no image saliency (Attn off); image_saliency.png not written")
    img_assign = img_out.assignment.argmax(-1).cpu().numpy()
    save("image_clusters", plots.image_clusters_figure(
        images=images, assignment=[token_grid(a, grid=grid) for a in img_assign], clusters=clusters, titles=titles))

    centers = [torch.as_tensor(it["centers"]) for it in d_items]
    groups = centers[0].shape[0]
    points = [submap_points(torch.as_tensor(it["neighborhoods"]), c) for it, c in zip(d_items, centers, strict=True)]
    centers_np = [c.numpy() for c in centers]
    sub_titles = [f"submap {j} (place of query {i})" for i, j in zip(examples, places, strict=True)]
    if pt_out.saliency is not None:
        psal = pt_out.saliency.float().cpu().numpy()
        save("point_saliency", plots.point_saliency_figure(
            points=points, centers=centers_np, saliency=[point_tokens(s, groups=groups) for s in psal],
            titles=sub_titles))
    else:
        log.info("diagnostics: the model has no point saliency (Attn off); point_saliency.png not written")
    pt_assign = pt_out.assignment.argmax(-1).cpu().numpy()
    save("point_clusters", plots.point_clusters_figure(
        points=points, centers=centers_np, assignment=[point_tokens(a, groups=groups) for a in pt_assign],
        clusters=pt_out.assignment.shape[-1], titles=sub_titles))

    k = top_indices.shape[1]
    for n, (qi, image) in enumerate(zip(examples, images, strict=True)):
        top = top_indices[n]
        cand = []
        for j in top:
            item = split.database[int(j)]
            cand.append(submap_points(torch.as_tensor(item["neighborhoods"]), torch.as_tensor(item["centers"])))
        save(f"retrieval_{n}", plots.retrieval_figure(
            query_image=image, candidates=cand, similarities=[float(v) for v in top_similarities[n]],
            distances=[float(dist[n, j]) for j in top], positive_radius=positive_radius,
            title=f"query {qi} and its top-{k} submaps (green: within {positive_radius:g} m)"))
    return out


def _embedding_figures(
    *, qd: np.ndarray, dd: np.ndarray, qp: np.ndarray, dp: np.ndarray, seed: int, out_dir: Path
) -> dict[str, Path]:
    n = len(qd) + len(dd)
    stride = max(1, -(-n // MAX_EMBEDDED))
    desc = np.concatenate([qd, dd])[::stride]
    is_query = np.concatenate([np.ones(len(qd), bool), np.zeros(len(dd), bool)])[::stride]
    pos = trajectory_position(positions=np.concatenate([qp, dp]), trajectory=dp)[::stride]
    out: dict[str, Path] = {}
    if len(desc) < 4:  # t-SNE needs a handful of points to mean anything
        log.info("diagnostics: %d descriptors, too few for a 2-D embedding", len(desc))
        return out
    methods: list[tuple[Literal["tsne", "umap"], str]] = [("tsne", "t-SNE")]
    if importlib.util.find_spec("umap") is not None:
        methods.append(("umap", "UMAP"))
    for method, label in methods:
        coords = embed_2d(descriptors=desc, method=method, seed=seed)
        fig = plots.embedding_figure(coords=coords, is_query=is_query, trajectory_position=pos, method=label)
        out[f"embedding_{method}"] = plots.save_png(fig, out_dir / f"embedding_{method}.png")
    return out


def write_study_plots(
    *,
    out_dir: Path,
    rows: Sequence[str],
    metrics: Sequence[str],
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    baseline: str | None = None,
    study: str = "study",
) -> dict[str, Path]:
    """Per-study PNGs for the parent run.

    values/low/high: (rows, metrics) means and interval bounds as in the report (NaN = missing);
    curves: {row: (ns, recall fractions)}, e.g. `evaluate.recall_at` on the row's per-query first-positive ranks.
    """
    out_dir = Path(out_dir)
    written = {
        "study_metrics": plots.save_png(
            plots.study_metrics_figure(rows=rows, metrics=metrics, values=values, low=low, high=high,
                                       baseline=baseline, title=f"{study}: metrics per row"),
            out_dir / "study_metrics.png"),
    }
    if curves:
        written["study_recall"] = plots.save_png(
            plots.study_recall_figure(curves=curves, baseline=baseline, title=f"{study}: Recall@N per row"),
            out_dir / "study_recall.png")
    return written
