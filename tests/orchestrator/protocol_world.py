"""A hand-written prepared dataset for the protocol tests: seconds to write, roles from the real 3 m split."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import yaml

from orchestrator.data.splits import assign_roles

SPLITS = {"a": "train", "b": "train", "v": "val", "t": "test"}


def write_dataset(root: Path, *, stored: tuple[int, int], frames: int = 16, spacing: float = 0.8,
                  splits: Mapping[str, str] = SPLITS, points: int = 200) -> Path:
    """Sequences of `frames` frames `spacing` m apart (random images and submaps), 1 km apart."""
    rng = np.random.default_rng(0)
    sequences = {}
    for s, (name, split) in enumerate(splits.items()):
        (root / name).mkdir(parents=True)
        positions = np.stack([np.arange(frames) * spacing + 1000.0 * s, np.zeros(frames)], axis=1)
        roles = assign_roles(positions=positions, spacing=3.0)
        lines = ["frame,east,north,role,image,submap"]
        for f in range(frames):
            cv2.imwrite(str(root / name / f"{f}.png"), rng.integers(0, 256, (*stored, 3), dtype=np.uint8))
            rng.normal(scale=5.0, size=(points, 4)).astype(np.float32).tofile(root / name / f"{f}.bin")
            lines.append(f"{f},{positions[f, 0]},{positions[f, 1]},{roles[f]},{name}/{f}.png,{name}/{f}.bin")
        (root / name / "index.csv").write_text("\n".join(lines) + "\n")
        sequences[name] = {"split": split, "frames": frames}
    (root / "dataset.yaml").write_text(yaml.safe_dump({"format": "i2ploc-prepared/1", "source": "synthetic",
                                                       "image_size": list(stored), "sequences": sequences}))
    return root
