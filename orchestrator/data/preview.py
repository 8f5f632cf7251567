"""`i2ploc data inspect DIR --out preview.png`: one picture to eyeball a prepared dataset.

Top: a query's image. Bottom left: its frame's submap from above, coloured by height. Bottom
right: the sequence's trajectory with database and query frames, the shown query, and the
database frames that count as its positives (planar distance <= radius).
"""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display; set before pyplot is imported
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from orchestrator.data.format import open_dataset, read_submap  # noqa: E402
from orchestrator.data.kitti360 import read_image  # noqa: E402
from orchestrator.errors import DataError  # noqa: E402
from orchestrator.util import atomic_write  # noqa: E402

log = logging.getLogger(__name__)


def positives(*, pos: np.ndarray, is_query: np.ndarray, shown: int, radius: float) -> np.ndarray:
    """Mask of the database frames within `radius` (planar) of frame `shown`, never `shown` itself:
    a database frame shown here is not its own positive (the protocol matches queries against the
    database, and a frame is at distance 0 from itself)."""
    mask = (~is_query) & (np.linalg.norm(pos - pos[shown], axis=1) <= radius)
    mask[shown] = False
    return mask


def render_preview(
    *, root: Path, out: Path, sequence: str | None = None, frame: int | None = None, radius: float = 20.0,
    dpi: int = 80,
) -> Path:
    """Write the preview PNG (atomically) and return its path. Default: the first evaluation
    sequence (else the first one) and its first query (else its first frame)."""
    ds = open_dataset(Path(root))
    names = list(ds.sequences)
    if sequence is None:
        evals = [n for n in names if ds.sequences[n].split in ("val", "test")]
        sequence = (evals or names)[0]
    if sequence not in ds.sequences:
        raise DataError(f"{root}: no sequence {sequence!r} (has {', '.join(names)})")
    records = ds.sequences[sequence].frames
    if not records:
        raise DataError(f"{Path(root) / sequence / 'index.csv'}: no frames")
    if frame is None:
        queries = [r for r in records if r.role == "query"]
        rec = (queries or list(records))[0]
    else:
        match = [r for r in records if r.frame == frame]
        if not match:
            raise DataError(f"{Path(root) / sequence / 'index.csv'}: no frame {frame}")
        rec = match[0]

    image = read_image(path=Path(root) / rec.image)
    points = read_submap(Path(root) / rec.submap)
    points = points[np.isfinite(points).all(axis=1)]
    pos = np.array([[r.east, r.north] for r in records])
    is_query = np.array([r.role == "query" for r in records])
    here = np.array([rec.east, rec.north])
    positive = positives(pos=pos, is_query=is_query, shown=records.index(rec), radius=radius)

    fig = plt.figure(figsize=(12, 8.5), dpi=dpi)
    grid = fig.add_gridspec(2, 2, height_ratios=[1.0, 1.3])
    ax_img = fig.add_subplot(grid[0, :])
    ax_img.imshow(image)
    ax_img.set_title(f"{sequence} frame {rec.frame} ({rec.role}) image {image.shape[0]}x{image.shape[1]}")
    ax_img.axis("off")

    ax_map = fig.add_subplot(grid[1, 0])
    # Draw low points first so roofs and poles stay visible from above.
    order = np.argsort(points[:, 2])
    sc = ax_map.scatter(points[order, 0], points[order, 1], c=points[order, 2], s=0.3, cmap="viridis",
                        vmin=np.percentile(points[:, 2], 2), vmax=np.percentile(points[:, 2], 98), linewidths=0)
    ax_map.plot([0], [0], marker="^", color="red", markersize=8)
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("x forward (m)")
    ax_map.set_ylabel("y left (m)")
    ax_map.set_title(f"submap from above: {len(points)} points, colour = z")
    fig.colorbar(sc, ax=ax_map, label="z (m)", shrink=0.8)

    ax_traj = fig.add_subplot(grid[1, 1])
    ax_traj.plot(pos[:, 0], pos[:, 1], color="0.8", linewidth=0.8, zorder=0)
    ax_traj.scatter(pos[~is_query, 0], pos[~is_query, 1], s=6, color="0.5", label=f"database ({(~is_query).sum()})")
    ax_traj.scatter(pos[is_query, 0], pos[is_query, 1], s=10, color="tab:blue", label=f"query ({is_query.sum()})")
    ax_traj.scatter(pos[positive, 0], pos[positive, 1], s=14, color="tab:green",
                    label=f"positives <= {radius:g} m ({positive.sum()})")
    ax_traj.scatter([here[0]], [here[1]], s=120, marker="*", color="tab:red", label="shown frame", zorder=5)
    ax_traj.add_patch(plt.Circle(tuple(here), radius, fill=False, color="tab:green", linestyle="--"))
    ax_traj.set_aspect("equal", adjustable="datalim")
    ax_traj.set_xlabel("east (m)")
    ax_traj.set_ylabel("north (m)")
    ax_traj.set_title(f"trajectory ({ds.sequences[sequence].split})")
    ax_traj.legend(loc="best", fontsize=8)
    fig.tight_layout()

    out = Path(out)
    try:
        atomic_write(out, lambda fh: fig.savefig(fh, format="png"))
    finally:
        plt.close(fig)
    log.info("preview of %s frame %d written to %s", sequence, rec.frame, out)
    return out
