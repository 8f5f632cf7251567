"""Query/database split along a trajectory (pure)."""

from __future__ import annotations

from typing import Literal

import numpy as np

Role = Literal["query", "database"]


def assign_roles(*, positions: np.ndarray, spacing: float = 3.0) -> list[Role]:
    """Walk the trajectory (N, 2 planar positions, in travel order); when the path travelled since
    the last query (or the start) exceeds `spacing` metres the frame becomes a query and the
    counter restarts, every other frame goes to the database. [code: the released split script]
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing=}")
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions must be (N, 2), got shape {pos.shape}")
    steps = np.r_[0.0, np.linalg.norm(np.diff(pos, axis=0), axis=1)]
    roles: list[Role] = []
    travelled = 0.0
    for step in steps:
        travelled += step
        if travelled > spacing:
            roles.append("query")
            travelled = 0.0
        else:
            roles.append("database")
    return roles
