"""CurrentDigests: a finished run counts as trained on the data of today only while the folder's
digest is the one it recorded; unknown on either side counts as the same data."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from cli_helpers import make_prepared

from orchestrator import tags as T
from orchestrator.data.lineage import CurrentDigests, dataset_digest


def _run(h: str, digest: str | None) -> SimpleNamespace:
    return SimpleNamespace(tags={T.CONFIG_HASH: h}, data_digest=digest)


def test_a_changed_index_marks_runs_on_the_old_data(tmp_path: Path) -> None:
    data = make_prepared(tmp_path / "d")
    before = dataset_digest(data)
    digests = CurrentDigests({"h1": data, "h2": tmp_path / "missing"})
    assert digests.current_run(_run("h1", before))
    assert digests.current_run(_run("h1", None))  # a run that logged no dataset
    assert digests.current_run(_run("h2", "0" * 16))  # no dataset.yaml: cannot tell
    assert digests.current_run(_run("other", "0" * 16))  # a hash the study does not plan
    index = data / "s_train" / "index.csv"
    index.write_text(index.read_text().replace(",3.0,0.0,", ",3.5,0.0,", 1))
    assert dataset_digest(data) != before
    assert digests.current_run(_run("h1", before))  # one instance reads a folder once
    fresh = CurrentDigests({"h1": data})
    assert not fresh.current_run(_run("h1", before))
    assert fresh.current_run(_run("h1", dataset_digest(data)))
