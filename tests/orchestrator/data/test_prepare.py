"""`prepare_kitti360` / `prepare_kitti` on (copies of) the real sample: output format, skips, atomicity."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from cli_helpers import run_cli

from orchestrator.data import kitti360 as k
from orchestrator.data.format import open_dataset
from orchestrator.data.prepare import prepare_kitti, prepare_kitti360
from orchestrator.errors import DataError

SEQ = "2013_05_28_drive_0000_sync"
# Where tests/conftest.py's `kitti360_sample` looks (a module-scoped fixture cannot use that one).
KITTI360_SAMPLE = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "kitti360-sample"


def _sample_copy(sample: Path, dest: Path, frames: dict[int, int]) -> Path:
    """A KITTI-360 tree with the sample's calibration and poses; `frames` maps new -> sample frame
    (a new number without a pose makes a frame the poses file lacks)."""
    shutil.copytree(sample / "calibration", dest / "calibration")
    (dest / "data_poses" / SEQ).mkdir(parents=True)
    shutil.copy(sample / "data_poses" / SEQ / "poses.txt", dest / "data_poses" / SEQ / "poses.txt")
    src, dst = k.Kitti360Layout(root=sample), k.Kitti360Layout(root=dest)
    for new, old in frames.items():
        for a, b in ((src.velodyne(SEQ, old), dst.velodyne(SEQ, new)),
                     (src.perspective_image(SEQ, old), dst.perspective_image(SEQ, new))):
            b.parent.mkdir(parents=True, exist_ok=True)
            b.symlink_to(a)
    return dest


@pytest.fixture(scope="module")
def prepared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not KITTI360_SAMPLE.is_dir():
        pytest.skip(f"real KITTI-360 sample not found at {KITTI360_SAMPLE}")
    base = tmp_path_factory.mktemp("prep")
    # Frame 0 has a scan and an image but no pose (poses start at frame 1): skipped and reported.
    root = _sample_copy(KITTI360_SAMPLE, base / "root", {729: 729, 2717: 2717, 1461: 1461, 0: 250})
    # Frame 1 has a pose and an image but its scan is missing: skipped and reported too.
    k.Kitti360Layout(root=root).perspective_image(SEQ, 1).symlink_to(
        k.Kitti360Layout(root=KITTI360_SAMPLE).perspective_image(SEQ, 250))
    prepare_kitti360(root=root, out=base / "out", panorama="perspective", splits=None, image_size=None)
    return base / "out"


def test_perspective_prepare_writes_the_prepared_format(prepared: Path) -> None:
    meta = yaml.safe_load((prepared / "dataset.yaml").read_text())
    assert meta["format"] == "i2ploc-prepared/1" and meta["source"] == "kitti360"
    assert meta["image_size"] == [376, 1408]
    assert meta["sequences"] == {SEQ: {"split": "test", "frames": 3}}
    with (prepared / SEQ / "index.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["frame"]) for r in rows] == [729, 1461, 2717]
    for r in rows:
        sub = np.fromfile(prepared / r["submap"], dtype=np.float32).reshape(-1, 4)
        assert len(sub) > 10000 and np.all(np.abs(sub[:, :2]) < 20)
        assert (prepared / r["image"]).is_file()
    # east/north are the world (x, y) of the pose: 729 and 2717 are 6.8 m apart.
    pos = {int(r["frame"]): np.array([float(r["east"]), float(r["north"])]) for r in rows}
    assert abs(np.linalg.norm(pos[729] - pos[2717]) - 6.8) < 0.1
    # The contract's reader accepts it.
    ds = open_dataset(prepared)
    assert len(ds.sequences[SEQ].frames) == 3


def test_a_frame_without_pose_is_skipped_and_reported(prepared: Path) -> None:
    meta = yaml.safe_load((prepared / "dataset.yaml").read_text())
    assert meta["skipped"] == [
        {"sequence": SEQ, "frame": 0, "reason": "no pose"},
        {"sequence": SEQ, "frame": 1, "reason": "no scan"},
    ]
    assert not (prepared / SEQ / "images" / f"{0:010d}.png").exists()
    assert not (prepared / SEQ / "images" / f"{1:010d}.png").exists()


def test_bad_scan_fails_with_its_name_and_leaves_nothing(kitti360_sample: Path, tmp_path: Path) -> None:
    root = _sample_copy(kitti360_sample, tmp_path / "root", {729: 729})
    bad = k.Kitti360Layout(root=root).velodyne(SEQ, 2717)
    bad.write_bytes(b"\x00" * 100)  # 100 bytes: not whole points
    out = tmp_path / "out"
    with pytest.raises(DataError, match=rf"{bad}: size 100 bytes is not a multiple of 16"):
        prepare_kitti360(root=root, out=out, panorama="perspective")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]  # no temp folder left behind


def test_wrong_image_size_and_existing_output(kitti360_sample: Path, tmp_path: Path) -> None:
    import cv2

    root = _sample_copy(kitti360_sample, tmp_path / "root", {729: 729})
    img = k.Kitti360Layout(root=root).perspective_image(SEQ, 729)
    img.unlink()
    cv2.imwrite(str(img), np.zeros((100, 200, 3), np.uint8))
    with pytest.raises(DataError, match=rf"{img}: image is 100x200 \(HxW\), expected 376x1408"):
        prepare_kitti360(root=root, out=tmp_path / "out", panorama="perspective")
    (tmp_path / "exists").mkdir()
    (tmp_path / "exists" / "dataset.yaml").write_text("format: x\n")
    with pytest.raises(DataError, match="already holds a prepared dataset"):
        prepare_kitti360(root=root, out=tmp_path / "exists", panorama="perspective")
    with pytest.raises(DataError, match="split of sequence"):
        prepare_kitti360(root=root, out=tmp_path / "o2", panorama="perspective", splits={SEQ: "training"})
    with pytest.raises(DataError, match="no sequence '0042'"):
        prepare_kitti360(root=root, out=tmp_path / "o2", panorama="perspective", splits={"0042": "train"})




# --------------------------------------------------------------------------- KITTI odometry


def _kitti_from_sample(sample: Path, dest: Path, *, frames: list[int], posed: int, with_tr: bool = True) -> Path:
    """KITTI odometry layout built from the real scans: Tr = R_rect . inv(T_velo<-cam0), poses in
    the first rectified camera's frame (y down), one line per frame."""
    src = k.Kitti360Layout(root=sample)
    calib = src.calibration
    persp = k.read_perspective(path=calib / "perspective.txt")
    c2v = k.read_cam_to_velo(path=calib / "calib_cam_to_velo.txt")
    c2p = k.read_cam_to_pose(path=calib / "calib_cam_to_pose.txt")["image_00"]
    poses = k.read_poses(path=src.poses(SEQ))
    seq = dest / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "image_2").mkdir()
    tr = persp.R_rect @ np.linalg.inv(c2v)
    lines = [f"P{i}: " + " ".join(f"{v:.6e}" for v in persp.P_rect.ravel()) for i in range(4)]
    if with_tr:
        lines.append("Tr: " + " ".join(f"{v:.9e}" for v in tr[:3].ravel()))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    # T_world<-rectcam0(f), then relative to the first frame.
    cam_world = {f: poses[f] @ c2p @ np.linalg.inv(persp.R_rect) for f in frames}
    first = np.linalg.inv(cam_world[frames[0]])
    (dest / "poses").mkdir()
    (dest / "poses" / "00.txt").write_text(
        "".join(" ".join(f"{v:.9e}" for v in (first @ cam_world[f])[:3].ravel()) + "\n" for f in frames[:posed]))
    for i, f in enumerate(frames):
        (seq / "velodyne" / f"{i:06d}.bin").symlink_to(src.velodyne(SEQ, f))
        (seq / "image_2" / f"{i:06d}.png").symlink_to(src.perspective_image(SEQ, f))
    return dest


def test_prepare_kitti_uses_raw_scans_and_planar_x_z(kitti360_sample: Path, tmp_path: Path) -> None:
    root = _kitti_from_sample(kitti360_sample, tmp_path / "kitti", frames=[729, 2717, 250, 1461], posed=3)
    out = tmp_path / "out"
    report = prepare_kitti(root=root, out=out, splits={"00": "test"}, image_size=(184, 616))
    assert report.sequences["00"]["frames"] == 3
    meta = yaml.safe_load((out / "dataset.yaml").read_text())
    assert meta["source"] == "kitti" and meta["image_size"] == [184, 616]
    assert meta["skipped"] == [{"sequence": "00", "frame": 3, "reason": "no pose"}]
    ds = open_dataset(out)
    recs = {r.frame: r for r in ds.sequences["00"].frames}
    # The stored "submap" is the raw scan itself.
    raw = k.read_velodyne(path=k.Kitti360Layout(root=kitti360_sample).velodyne(SEQ, 2717))
    np.testing.assert_array_equal(np.fromfile(out / recs[1].submap, dtype=np.float32).reshape(-1, 4), raw)
    # Planar (x, z) in the camera frame keeps the real distances: 729 -> 2717 is 6.8 m, 729 -> 250 ~ 282 m.
    poses = k.read_poses(path=k.Kitti360Layout(root=kitti360_sample).poses(SEQ))
    for i, f in ((1, 2717), (2, 250)):
        d = np.hypot(recs[i].east - recs[0].east, recs[i].north - recs[0].north)
        # Positions are the Velodyne's; the IMU poses differ from it by a fixed lever arm (~1 m).
        assert abs(d - np.linalg.norm(poses[f][:2, 3] - poses[729][:2, 3])) < 2.0, (f, d)
    assert abs(np.hypot(recs[1].east - recs[0].east, recs[1].north - recs[0].north) - 6.8) < 0.5


def test_kitti_calib_without_tr_says_so(kitti360_sample: Path, tmp_path: Path) -> None:
    root = _kitti_from_sample(kitti360_sample, tmp_path / "kitti", frames=[729, 2717], posed=2, with_tr=False)
    with pytest.raises(DataError, match=r"calib\.txt: no 'Tr' .*colour/velodyne archives lacks it"):
        prepare_kitti(root=root, out=tmp_path / "out", splits={"00": "train"})
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_prepare_cli_writes_a_dataset_check_accepts(kitti360_sample: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    root = _sample_copy(kitti360_sample, tmp_path / "root", {729: 729, 1461: 1461})
    assert run_cli(monkeypatch, "data", "prepare", "kitti360", "--root", str(root), "--out", str(tmp_path / "o"),
                   "--perspective", "--split", f"{SEQ}=val") == 0
    assert yaml.safe_load((tmp_path / "o" / "dataset.yaml").read_text())["sequences"][SEQ]["split"] == "val"
    assert run_cli(monkeypatch, "data", "check", str(tmp_path / "o")) == 0


def test_prepare_cli_bad_input_exits_2(kitti360_sample: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    root = _sample_copy(kitti360_sample, tmp_path / "root", {729: 729})
    # Stitch mode (the default) on a root without fisheye images: every frame is skipped, one line, exit 2.
    assert run_cli(monkeypatch, "data", "prepare", "kitti360", "--root", str(root), "--out", str(tmp_path / "p")) == 2
    err = capsys.readouterr().err
    assert "nothing to prepare" in err and "no image" in err
    assert run_cli(monkeypatch, "data", "prepare", "kitti", "--root", str(root), "--out", str(tmp_path / "q")) == 2
    assert "a KITTI odometry root?" in capsys.readouterr().err
    assert run_cli(monkeypatch, "data", "prepare", "kitti360", "--root", str(root), "--out", str(tmp_path / "r"),
                   "--split", "0000=everything") == 2
    assert "expected SEQUENCE=train|val|test" in capsys.readouterr().err
    assert not (tmp_path / "p").exists() and not (tmp_path / "q").exists() and not (tmp_path / "r").exists()


# --------------------------------------------------------------------------- sequences in worker processes


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from orchestrator.data import synth

    # Three short sequences (train, val, test): enough for two workers to each take one.
    return synth.synthesize(out=tmp_path_factory.mktemp("synthroot") / "d", preset="tiny", sequences=3, seed=2,
                            frames=8, prepare=False, workers=1).raw


@pytest.mark.slow
def test_parallel_prepare_writes_the_same_bytes_as_one_process(synthetic_root: Path, tmp_path: Path) -> None:
    inline = prepare_kitti360(root=synthetic_root, out=tmp_path / "inline", panorama="rendered", workers=0)
    pooled = prepare_kitti360(root=synthetic_root, out=tmp_path / "pooled", panorama="rendered", workers=2)
    a, b = _tree(tmp_path / "inline"), _tree(tmp_path / "pooled")
    assert len(inline.sequences) == 3 and sum(s["frames"] for s in inline.sequences.values()) > 0
    assert sum(k.endswith(".bin") for k in a) == sum(s["frames"] for s in inline.sequences.values())
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert pooled.sequences == inline.sequences and pooled.skipped == inline.skipped


def test_an_error_in_a_worker_is_the_same_one_line_error_and_leaves_nothing(synthetic_root: Path,
                                                                            tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(synthetic_root, root)
    names = k.Kitti360Layout(root=root).sequences()
    bad = sorted(k.Kitti360Layout(root=root).velodyne_dir(names[1]).glob("*.bin"))[-1]
    bad.write_bytes(b"\x00" * 100)
    out = tmp_path / "out"
    with pytest.raises(DataError, match=rf"^{bad}: size 100 bytes is not a multiple of 16"):
        prepare_kitti360(root=root, out=out, panorama="rendered", workers=2)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]  # no staging folder left behind
