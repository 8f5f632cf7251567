"""On-disk cache of point groupings, so later epochs and later runs skip subsampling, FPS and kNN.

Layout: `<dataset>/.cache/groups/<key[:2]>/<key>.npy`, one int32 array (G, k) per entry: the
rows of the submap file (centre first) that make up each group. Indices rather than
coordinates keep an entry a third of the size of the float32 neighbourhoods (paper preset:
393 KB instead of 1.2 MB); a hit still reads the submap, which costs milliseconds.

The key is a hash of (the submap's path relative to the dataset, its mtime in ns and size,
N, G, k, the subsample seed, the format version): rewriting a submap or changing any of the
sizes gives a new key, and stale entries are simply never read again (delete `.cache` to
reclaim the space). Entries are written to a temporary name and renamed, so concurrent
loader workers and interrupted runs never leave a half-written file under a final name;
an unreadable or malformed entry counts as a miss and is rewritten.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from orchestrator.util import atomic_write

log = logging.getLogger(__name__)

# Bump when the grouping algorithm or the stored layout changes, so old entries stop matching.
CACHE_FORMAT = "groups-v1"


class GroupCache:
    """Grouping indices on disk. `hits` / `misses` / `writes` count this process's look-ups."""

    def __init__(self, *, directory: Path) -> None:
        self.directory = Path(directory)
        self.hits = 0
        self.misses = 0
        self.writes = 0
        self._writable = True

    def key(
        self,
        *,
        file: Path,
        relative_name: str,
        num_points: int,
        num_groups: int,
        group_size: int,
        subsample_seed: int,
    ) -> str:
        st = os.stat(file)
        blob = "|".join(
            str(v)
            for v in (CACHE_FORMAT, relative_name, st.st_mtime_ns, st.st_size, num_points, num_groups,
                      group_size, subsample_seed)
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:32]

    def path_for(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.npy"

    def load(self, key: str, *, shape: tuple[int, int], num_rows: int) -> NDArray[np.int32] | None:
        """The stored (G, k) indices, or None when absent or not valid for a file of `num_rows` rows."""
        path = self.path_for(key)
        try:
            arr = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            self.misses += 1
            return None
        except (OSError, ValueError) as err:
            log.warning("grouping cache entry %s unreadable (%s); recomputing", path, err)
            self.misses += 1
            return None
        if arr.shape != shape or arr.dtype != np.int32 or (arr.size and not (0 <= arr.min() and arr.max() < num_rows)):
            log.warning("grouping cache entry %s does not match its submap; recomputing", path)
            self.misses += 1
            return None
        self.hits += 1
        return arr

    def store(self, key: str, indices: NDArray[np.integer]) -> None:
        if not self._writable:
            return
        arr = np.ascontiguousarray(indices, dtype=np.int32)
        try:
            atomic_write(self.path_for(key), lambda fh: np.save(fh, arr, allow_pickle=False))
            self.writes += 1
        except OSError as err:
            # A read-only dataset still trains, only without the speed-up: say so once.
            self._writable = False
            log.warning("grouping cache %s not writable (%s); continuing without caching", self.directory, err)
