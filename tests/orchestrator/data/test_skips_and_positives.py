"""`data prepare` names what it skipped; `data inspect` does not count the shown frame among its positives."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_cli

from orchestrator.data import kitti360 as k
from orchestrator.data.prepare import SKIPPED_SHOWN, skipped_lines
from orchestrator.data.preview import positives

SEQ = "2013_05_28_drive_0000_sync"


def test_skipped_lines_one_per_sequence_and_one_per_frame_reason() -> None:
    # The standing start of every sequence (frames 0-1 without a pose) is one line, not one per frame.
    skipped = [{"sequence": "t", "reason": "no poses file (data_poses/t/poses.txt)"}]
    skipped += [{"sequence": f"s{j}", "frame": f, "reason": "no pose"} for j in range(SKIPPED_SHOWN + 2) for f in (0, 1)]
    skipped += [{"sequence": "s0", "frame": 7, "reason": "no scan"}, {"sequence": "s0", "frame": 9, "reason": "no pose"}]
    lines = skipped_lines(skipped)
    assert lines[0] == "t: no poses file (data_poses/t/poses.txt)"
    named = "; ".join(["s0 frames 0-1, 9"] + [f"s{j} frames 0-1" for j in range(1, SKIPPED_SHOWN)])
    assert lines[1] == f"{2 * (SKIPPED_SHOWN + 2) + 1} frames: no pose ({named} and 2 more sequences; all in " \
                       "dataset.yaml `skipped`)"
    assert lines[2] == "1 frame: no scan (s0 frame 7; all in dataset.yaml `skipped`)"
    assert len(lines) == 3
    assert skipped_lines([]) == []


def test_prepare_console_names_the_skipped_frame(kitti360_sample: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    # Frame 0 has a scan and an image but no pose (the sample's poses start later): skipped.
    root = tmp_path / "root"
    shutil.copytree(kitti360_sample / "calibration", root / "calibration")
    (root / "data_poses" / SEQ).mkdir(parents=True)
    shutil.copy(kitti360_sample / "data_poses" / SEQ / "poses.txt", root / "data_poses" / SEQ / "poses.txt")
    src, dst = k.Kitti360Layout(root=kitti360_sample), k.Kitti360Layout(root=root)
    for new, old in {729: 729, 0: 250}.items():
        for a, b in ((src.velodyne(SEQ, old), dst.velodyne(SEQ, new)),
                     (src.perspective_image(SEQ, old), dst.perspective_image(SEQ, new))):
            b.parent.mkdir(parents=True, exist_ok=True)
            b.symlink_to(a)
    code = run_cli(monkeypatch, "data", "prepare", "kitti360", "--root", str(root), "--out", str(tmp_path / "o"),
                   "--perspective")
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"skipped 1 frame: no pose ({SEQ} frame 0;" in captured.out + captured.err


def test_a_database_frame_is_not_its_own_positive() -> None:
    # frames on a line, 1 m apart; 0 and 4 are queries, the rest database
    pos = np.array([[float(i), 0.0] for i in range(6)])
    is_query = np.array([True, False, False, False, True, False])
    shown_db = positives(pos=pos, is_query=is_query, shown=2, radius=1.5)
    assert np.flatnonzero(shown_db).tolist() == [1, 3]  # its database neighbours, not frame 2 itself
    shown_query = positives(pos=pos, is_query=is_query, shown=4, radius=1.5)
    assert np.flatnonzero(shown_query).tolist() == [3, 5]
    assert not positives(pos=pos, is_query=is_query, shown=5, radius=0.5).any()
