"""Stitching the two fisheyes of the synthetic world reproduces its directly rendered panorama."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.data import kitti360 as k
from orchestrator.data.rig import CAM_TO_POSE, FISHEYES
from orchestrator.data.stitch import FISHEYE_NAMES, build_stitch_maps, rig_stitch_maps, stitch
from orchestrator.data.synth import synthesize


@pytest.fixture(scope="module")
def synth_raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    return synthesize(out=out, preset="tiny", sequences=1, seed=0, frames=6, prepare=False).raw


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64))[mask] ** 2)
    return float(10.0 * np.log10(255.0**2 / mse))


def test_stitched_panorama_matches_the_rendered_one(synth_raw: Path) -> None:
    layout = k.Kitti360Layout(root=synth_raw)
    seq = layout.sequences()[0]
    fisheyes = {n: k.read_fisheye_yaml(path=layout.calibration / f"{n}.yaml") for n in FISHEYE_NAMES}
    cam_to_pose = k.read_cam_to_pose(path=layout.calibration / "calib_cam_to_pose.txt")
    frames = sorted(k.frames_in(folder=layout.panorama_image(seq, 0).parent, suffix=".png"))
    reference = k.read_image(path=layout.panorama_image(seq, frames[-1]))
    maps = rig_stitch_maps(fisheyes=fisheyes, cam_to_pose=cam_to_pose, size=reference.shape[:2])
    assert maps.coverage.mean() > 0.95  # two 185-degree lenses see (almost) everything
    images = [k.read_image(path=layout.fisheye_image(seq, frames[-1], camera=n[-2:])) for n in FISHEYE_NAMES]
    stitched = stitch(images=images, maps=maps)
    assert stitched.shape == reference.shape and stitched.dtype == np.uint8
    psnr = _psnr(stitched, reference, maps.coverage)
    assert psnr >= 20.0, psnr
    # The check has teeth: the same fisheyes swapped left/right (or a panorama of another frame) fail it.
    swapped = stitch(images=images[::-1], maps=rig_stitch_maps(
        fisheyes={"image_02": fisheyes["image_03"], "image_03": fisheyes["image_02"]},
        cam_to_pose=cam_to_pose, size=reference.shape[:2]))
    assert _psnr(swapped, reference, maps.coverage) < psnr - 3.0


def test_blend_weights_partition_the_coverage() -> None:
    maps = rig_stitch_maps(fisheyes=FISHEYES, cam_to_pose=CAM_TO_POSE, size=(64, 128))
    total = np.sum(maps.weights, axis=0)
    np.testing.assert_allclose(total[maps.coverage], 1.0, atol=1e-5)
    assert np.all(total[~maps.coverage] == 0)
    both = (maps.weights[0] > 0) & (maps.weights[1] > 0)
    # The overlap is a band in front and behind (the lenses look left and right), not the sides.
    cols = np.nonzero(both.any(axis=0))[0]
    horizon = both[24:40]  # near the poles every direction is close to both lenses' edges
    assert both.any() and not horizon[:, 32].any() and not horizon[:, 96].any()
    assert 64 in cols or 63 in cols  # straight ahead (lon = 0) is seen by both


def test_maps_reject_bad_sizes() -> None:
    with pytest.raises(ValueError, match="size"):
        build_stitch_maps(cameras=[FISHEYES["image_02"]], cam_to_pano=[np.eye(4)], size=(100, 100))
    maps = build_stitch_maps(cameras=[FISHEYES["image_02"]], cam_to_pano=[np.eye(4)], size=(16, 32))
    with pytest.raises(ValueError, match="calibration says"):
        stitch(images=[np.zeros((10, 10, 3), np.uint8)], maps=maps)


def test_prepare_stitch_mode_matches_rendered_mode(synth_raw: Path, tmp_path: Path) -> None:
    from orchestrator.data.prepare import prepare_kitti360

    size = k.read_image(path=k.Kitti360Layout(root=synth_raw).panorama_image(
        k.Kitti360Layout(root=synth_raw).sequences()[0], 2)).shape[:2]
    reports = {mode: prepare_kitti360(root=synth_raw, out=tmp_path / mode, panorama=mode, splits=None,
                                      image_size=size)
               for mode in ("stitch", "rendered")}
    seq = next(iter(reports["stitch"].sequences))
    assert reports["stitch"].sequences == reports["rendered"].sequences
    # The synthetic world, like the real one, has frames before the first pose.
    assert {"sequence": seq, "frame": 0, "reason": "no pose"} in reports["stitch"].skipped
    import yaml

    assert yaml.safe_load((tmp_path / "stitch" / "dataset.yaml").read_text())["source"] == "synthetic"
    maps = rig_stitch_maps(fisheyes={n: k.read_fisheye_yaml(path=synth_raw / "calibration" / f"{n}.yaml")
                                     for n in FISHEYE_NAMES},
                           cam_to_pose=k.read_cam_to_pose(path=synth_raw / "calibration" / "calib_cam_to_pose.txt"),
                           size=size)
    for png in sorted((tmp_path / "rendered" / seq / "images").iterdir()):
        stitched = k.read_image(path=tmp_path / "stitch" / seq / "images" / png.name)
        assert _psnr(stitched, k.read_image(path=png), maps.coverage) >= 20.0
