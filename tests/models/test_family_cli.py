"""`i2ploc model summary` of the KITTI voxel families and the model section's value checks, through the
installed CLI in a subprocess."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_helpers import assert_one_error_line, run_i2ploc


@pytest.mark.slow
@pytest.mark.parametrize(("family", "image", "point"), [("vxp", 21_768_833, 5_891_457),
                                                        ("cattaneo", 14_846_017, 11_196_864)])
def test_paper_summary_of_the_voxel_families_prints_method_mds_counts(family: str, image: int, point: int,
                                                                     tmp_path: Path) -> None:
    res = run_i2ploc("model", "summary", "--preset", "paper", "--set", f"model.family={family}", "--json",
                     cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    towers = json.loads(res.stdout)["towers"]
    assert towers["image"]["trainable"] == image and towers["point"]["trainable"] == point


@pytest.mark.parametrize(("setting", "needle"), [
    ("model.image_size=[0, 0]", "model.image_size.0: Input should be greater than or equal to 1"),
    ("model.family=vxpp", "model.family: unknown value vxpp"),
])
def test_bad_model_values_are_one_line_exit_2(setting: str, needle: str, tmp_path: Path) -> None:
    res = run_i2ploc("model", "summary", "--set", setting, cwd=tmp_path)
    assert_one_error_line(res, code=2, needle=needle)


def test_a_key_the_family_does_not_read_is_named(tmp_path: Path) -> None:
    res = run_i2ploc("model", "summary", "--set", "model.family=ae_spherical", "--set", "model.image_dim=32",
                     cwd=tmp_path)
    assert_one_error_line(res, code=2, needle="unknown key 'model.image_dim' (model.family ae_spherical does not read it)")
