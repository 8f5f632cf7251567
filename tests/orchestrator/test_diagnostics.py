"""Per-run diagnostics end to end: a real tiny model on a real (synthetic) prepared dataset -> PNGs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.image import imread
from train_world import tiny_world

from models.i2ploc import build_model
from orchestrator import diagnostics, evaluate
from orchestrator.config import resolve_config
from orchestrator.data.datasets import build_datasets
from orchestrator.train import encode_split


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_world(tmp_path_factory)


def _inputs(world: Path, **overrides):
    cfg = resolve_config(preset="tiny", overrides={"data.path": str(world), "data.num_points": 1024, **overrides})
    torch.manual_seed(0)
    model = build_model(cfg.model)
    split = build_datasets(data=cfg.data, model=cfg.model, seed=0).val
    enc = encode_split(model=model, split=split, batch_size=16, device=torch.device("cpu"), precision="fp32")
    return model, split, {
        "query_descriptors": enc["img"], "database_descriptors": enc["pc"],
        "query_positions": enc["img_pos"], "database_positions": enc["pc_pos"],
    }


def test_writes_every_plot_as_a_decodable_png(world: Path, tmp_path: Path) -> None:
    model, split, desc = _inputs(world)
    model.train()
    paths = diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path, num_examples=2, **desc)
    expected = {"recall_curve", "pr_curve", "similarity_matrix", "image_saliency", "point_saliency", "image_clusters",
                "point_clusters", "retrieval_0", "retrieval_1", "embedding_tsne"}
    assert expected <= set(paths)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{k}.png" for k in paths)  # nothing else left
    for path in paths.values():
        pixels = imread(path)
        assert pixels.shape[0] > 100 and pixels.shape[1] > 100
        assert pixels[..., :3].std() > 0.02, f"{path.name} looks blank"
    assert model.training  # handed back in the mode it came in


def test_no_saliency_plots_when_attn_is_off(world: Path, tmp_path: Path) -> None:
    model, split, desc = _inputs(world, **{"model.saliency": False})
    paths = diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path, num_examples=1,
                                              embedding=False, **desc)
    assert "image_saliency" not in paths and "point_saliency" not in paths
    assert {"image_clusters", "point_clusters", "retrieval_0"} <= set(paths)


def test_the_evaluation_s_retrieval_draws_the_same_curves(world: Path, tmp_path: Path) -> None:
    # The run hands over its evaluation instead of a second retrieval: the pictures must not change.
    model, split, desc = _inputs(world)
    result = evaluate.evaluate_direction(query_descriptors=desc["query_descriptors"],
                                         query_positions=desc["query_positions"],
                                         database_descriptors=desc["database_descriptors"],
                                         database_positions=desc["database_positions"], radius=20.0)
    own = diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path / "own", num_examples=0,
                                            embedding=False, **desc)
    reused = diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path / "reused", num_examples=0,
                                               embedding=False, evaluated=result, **desc)
    assert set(own) == set(reused) == {"recall_curve", "pr_curve", "similarity_matrix"}
    for name in own:
        np.testing.assert_array_equal(imread(own[name]), imread(reused[name]), err_msg=name)
    short = dataclasses.replace(result, records=dataclasses.replace(
        result.records, first_positive_rank=result.records.first_positive_rank[:-1]))
    with pytest.raises(ValueError, match="queries"):
        diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path / "bad", num_examples=0,
                                          embedding=False, evaluated=short, **desc)


def test_mismatched_inputs_are_rejected(world: Path, tmp_path: Path) -> None:
    model, split, desc = _inputs(world)
    desc["query_positions"] = desc["query_positions"][:-1]
    with pytest.raises(ValueError, match="disagree"):
        diagnostics.write_run_diagnostics(model=model, split=split, out_dir=tmp_path, **desc)


def test_token_grid_drops_a_leading_class_token() -> None:
    values = np.arange(1 + 2 * 3)
    np.testing.assert_array_equal(diagnostics.token_grid(values, grid=(2, 3)), np.arange(1, 7).reshape(2, 3))
    np.testing.assert_array_equal(diagnostics.token_grid(values[1:], grid=(2, 3)), np.arange(1, 7).reshape(2, 3))
    with pytest.raises(ValueError):
        diagnostics.token_grid(np.arange(5), grid=(2, 3))
    np.testing.assert_array_equal(diagnostics.point_tokens(np.arange(5), groups=4), np.arange(1, 5))


def test_trajectory_position_is_arc_length_of_the_nearest_point() -> None:
    traj = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    pos = diagnostics.trajectory_position(positions=np.array([[0.1, 0.2], [3.2, 3.9], [2.9, -0.5]]), trajectory=traj)
    np.testing.assert_allclose(pos, [0.0, 7.0, 3.0])
    # a jump to another sequence of the split (shifted far east) is not travelled distance
    far = np.vstack([traj, traj + [1e7, 0.0]])
    pos = diagnostics.trajectory_position(positions=far[[2, 5]], trajectory=far)
    np.testing.assert_allclose(pos, [7.0, 14.0])


def test_example_indices_spread_over_the_split() -> None:
    assert diagnostics.example_indices(count=3, total=21) == [0, 10, 20]
    assert diagnostics.example_indices(count=5, total=2) == [0, 1]
    assert diagnostics.example_indices(count=3, total=0) == []


def test_denormalize_undoes_the_dataset_normalisation() -> None:
    rgb = np.random.default_rng(0).uniform(0, 1, (4, 5, 3))
    normalised = ((rgb - diagnostics.IMAGE_MEAN) / diagnostics.IMAGE_STD).transpose(2, 0, 1)
    np.testing.assert_allclose(diagnostics.denormalize_image(torch.from_numpy(normalised)), rgb, atol=1e-12)
