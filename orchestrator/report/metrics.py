"""One naming scheme for report columns: what `--metric` accepts and which logged key it reads.

Accepted spellings of one metric: `recall@1`, `recall_at_1` (MLflow's: "@" is not allowed there),
`test/recall@1`, `test/recall_at_1`; `val/NAME` and `best/val/NAME` both mean the validation value
of the SELECTED checkpoint (the runner logs it as `best/val/NAME`; the plain `val/NAME` history holds
the last epoch). A scope between split and name selects one test sequence (`test/SEQ/recall@1`,
logged per sequence); `3d2d/` selects the reverse direction.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from orchestrator.tracking import metric_key

BEST_EPOCH = "best_epoch"  # the runner's metric: epoch of the validation-selected checkpoint
REVERSE = "3d2d"  # the point-cloud -> image direction's prefix
SPLITS = ("test", "val")
# The config key (flattened, as logged in the run's params) that names the max F1 definition;
# the runner also tags it (tags.MAX_F1_DEFINITION). Names and meanings: evaluate.F1_DEFINITIONS.
F1_DEFINITION_PARAM = "eval.f1"
NO_POSITIVE_PARAM = "eval.no_positive"  # how Recall@N counts queries without a positive: "fail" | "exclude"
NO_POSITIVE_POLICIES = {
    "fail": "queries without a positive in the database count as failures (the paper's denominator: all queries)",
    "exclude": "queries without a positive in the database are left out of Recall@N (not the paper's denominator)",
}
LEGACY_F1_DEFINITION = "place_recognition"  # what runs logged before the definition was a setting
F1_DEFINITIONS = {
    "paper": "the paper's definition (only the top-1 is judged: rejected with the top-1 within 20 m is a false "
             "negative, beyond it a true negative; accepted when similarity > threshold; DATA_AND_PROTOCOL.md "
             "section 3)",
    "place_recognition": "the place-recognition definition (rejected with any positive in the database is a "
                         "false negative; reads 0.03-0.10 below the paper's)",
}


@dataclass(frozen=True)
class MetricName:
    name: str  # canonical: "test/recall@1", "val/max_f1", "test/SEQ/recall@1", "test/3d2d/ap"
    split: str  # "test" | "val"
    scope: str | None  # a test sequence, or None for all queries
    direction: str  # "2d3d" | "3d2d"
    base: str  # "recall@1", "max_f1", "ap", ...

    @property
    def logged(self) -> str:
        """The key in a run's metrics (our spelling; tracking decodes MLflow's "_at_")."""
        return f"best/{self.name}" if self.split == "val" else self.name


def parse_metric(text: str) -> MetricName:
    """Any accepted spelling -> its canonical MetricName (no check that a run logged it)."""
    t = metric_key(text.strip())
    if t.startswith("best/"):
        t = t[len("best/"):]
    parts = [p for p in t.split("/")]
    if parts[0] not in SPLITS:
        parts = ["test", *parts]
    split, middle, base = parts[0], parts[1:-1], parts[-1] if len(parts) > 1 else ""
    direction = REVERSE if REVERSE in middle else "2d3d"
    scopes = [p for p in middle if p != REVERSE]
    return MetricName(name="/".join(parts), split=split, scope="/".join(scopes) or None, direction=direction,
                      base=base)


def known_metrics(results: Iterable[object]) -> set[str]:
    """Canonical names of the report columns the runs' logged metrics can fill."""
    out: set[str] = set()
    for r in results:
        for key in getattr(r, "metrics", {}):
            if key.startswith("best/val/"):
                out.add(key[len("best/"):])
            elif key.startswith("test/"):
                out.add(key)
    return out


def sequences(results: Iterable[object]) -> list[str]:
    """Test sequences the runs logged metrics of (`test/SEQ/NAME`), in sorted order."""
    found = set()
    for name in known_metrics(results):
        m = parse_metric(name)
        if m.split == "test" and m.scope is not None:
            found.add(m.scope)
    return sorted(found)
