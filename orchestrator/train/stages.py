"""Training stages of the KITTI baselines (METHOD.md section 9): which tower trains when, on what loss.

Cattaneo et al. and VXP both train the IMAGE network first (the teacher, batch-hard triplets over
the frames' poses), then freeze it and train the LiDAR student against it: Cattaneo by regressing
the teacher's descriptor of the same frame; VXP first aligning each in-image voxel with the
teacher's token at its pixel (local), then regressing the descriptor (global). `StagePlan` is
what a training loop asks, per epoch:

- `index_at(epoch)`: the stage of a (1-based) epoch. The published epochs (100 / 50 and
  100 / 30 / 50) are split proportionally over `train.epochs`, so the stage of an epoch is a pure
  function of the epoch: a run resumed inside a stage (from an epoch or a mid-epoch checkpoint)
  is in the same stage with the same frozen tower.
- `enter(model, epoch)`: freezes the tower the stage does not train (requires_grad off, eval mode:
  BatchNorm statistics and dropout of a frozen teacher stay as trained).
- `lr(epoch)`: the stage's Adam rate with its step decay (x0.95 every 1 or 2 epochs, floored),
  counted from the stage's first epoch.
- `loss(img, pc, positions)`: the stage's loss terms, "total" first.
- `state(epoch)`: what a checkpoint records (the stage index and name; the rest follows from the
  epoch) and what MLflow logs as `train/stage`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import Tensor, nn

from models.saliency import TowerOutput
from models.stage_losses import batch_hard_triplet, distill_smooth_l1, pose_masks, voxel_pixel_alignment

Tower = Literal["image", "point"]
StageLossKind = Literal["triplet", "distill", "align"]


@dataclass(frozen=True)
class Stage:
    name: str
    published_epochs: int  # the code's epochs; train.epochs is split in these proportions
    trains: Tower
    loss: StageLossKind
    lr: float  # Adam
    weight_decay: float
    gamma: float  # the rate times gamma every `step_epochs` epochs of the stage
    step_epochs: int
    lr_floor: float  # absolute


# METHOD.md section 9. The teachers: batch-hard triplet (margin 0.3, swap), positives <= 10 m, negatives
# > 25 m, Adam 1e-5 wd 1e-6, x0.95 every 2 epochs, floor 1e-6. Cattaneo's student: SmoothL1 to the
# teacher's descriptor, Adam 1e-5 wd 1e-6, x0.95 per epoch (no floor given: the teacher's). VXP's
# students: Adam 1e-4, x0.95 every 2 epochs (local, wd 1e-6) / per epoch (global, no wd given:
# Adam's 0), floor x0.05 of the start.
_TEACHER = dict(trains="image", loss="triplet", lr=1e-5, weight_decay=1e-6, gamma=0.95, step_epochs=2,
                lr_floor=1e-6)
STAGED_RECIPES: dict[str, tuple[Stage, ...]] = {
    "cattaneo": (
        Stage("teacher", 100, **_TEACHER),
        Stage("student", 50, trains="point", loss="distill", lr=1e-5, weight_decay=1e-6, gamma=0.95,
              step_epochs=1, lr_floor=1e-6),
    ),
    "vxp": (
        Stage("teacher", 100, **_TEACHER),
        Stage("local", 30, trains="point", loss="align", lr=1e-4, weight_decay=1e-6, gamma=0.95, step_epochs=2,
              lr_floor=5e-6),
        Stage("global", 50, trains="point", loss="distill", lr=1e-4, weight_decay=0.0, gamma=0.95, step_epochs=1,
              lr_floor=5e-6),
    ),
}
# the family each staged recipe trains (its towers are a teacher and a student)
RECIPE_FAMILY = {"cattaneo": "cattaneo", "vxp": "vxp"}


def split_epochs(published: list[int], total: int) -> list[int]:
    """`total` epochs in the proportions of `published` (largest remainder), each stage >= 1."""
    if total < len(published):
        raise ValueError(f"{len(published)} training stages need train.epochs >= {len(published)}, got {total}")
    weight = sum(published)
    exact = [total * p / weight for p in published]
    out = [max(1, int(e)) for e in exact]
    while sum(out) > total:  # the minimum of 1 took epochs from the largest stage
        out[out.index(max(out))] -= 1
    by_remainder = sorted(range(len(published)), key=lambda i: (-(exact[i] - int(exact[i])), i))
    for i in by_remainder[: total - sum(out)]:
        out[i] += 1
    return out


class StagePlan:
    def __init__(self, *, recipe: str, epochs: int, positive_radius: float = 10.0, negative_radius: float = 25.0,
                 margin: float = 0.3) -> None:
        if recipe not in STAGED_RECIPES:
            raise ValueError(f"no staged recipe {recipe!r}; staged recipes: {', '.join(STAGED_RECIPES)}")
        self.recipe, self.stages = recipe, STAGED_RECIPES[recipe]
        self.epochs = split_epochs([s.published_epochs for s in self.stages], epochs)
        self.positive_radius, self.negative_radius, self.margin = positive_radius, negative_radius, margin

    def index_at(self, epoch: int) -> int:
        """The stage of 1-based `epoch` (epochs past the last stage stay in it)."""
        end = 0
        for i, n in enumerate(self.epochs):
            end += n
            if epoch <= end:
                return i
        return len(self.epochs) - 1

    def stage_at(self, epoch: int) -> Stage:
        return self.stages[self.index_at(epoch)]

    def first_epoch(self, index: int) -> int:
        return 1 + sum(self.epochs[:index])

    def lr(self, epoch: int) -> float:
        i = self.index_at(epoch)
        s = self.stages[i]
        decays = (epoch - self.first_epoch(i)) // s.step_epochs
        return max(s.lr * s.gamma ** decays, s.lr_floor)

    def enter(self, model: nn.Module, epoch: int) -> Stage:
        """Freeze the tower the stage does not train (no gradient, eval mode); call after model.train()."""
        stage = self.stage_at(epoch)
        towers = {"image": model.image_tower, "point": model.point_tower}
        for name, tower in towers.items():
            trains = name == stage.trains
            for p in tower.parameters():
                p.requires_grad_(trains)
            tower.train(trains and model.training)
        return stage

    def terms(self, epoch: int) -> tuple[str, ...]:
        """The names `loss` returns in `epoch` (what a loop sums and logs)."""
        return ("total", "nonzero_triplets") if self.stage_at(epoch).loss == "triplet" else ("total",)

    def loss(self, *, img: TowerOutput, pc: TowerOutput, positions: Tensor, epoch: int) -> dict[str, Tensor]:
        """The stage's loss terms, in fp32 (the descriptors may come from a bf16 forward)."""
        stage = self.stage_at(epoch)
        if stage.loss == "triplet":
            pos, neg = pose_masks(positions, positive_radius=self.positive_radius,
                                  negative_radius=self.negative_radius)
            total, nonzero = batch_hard_triplet(img.descriptor.float(), positives=pos, negatives=neg,
                                                margin=self.margin)
            return {"total": total, "nonzero_triplets": nonzero}
        if stage.loss == "distill":
            return {"total": distill_smooth_l1(pc.descriptor.float(), img.descriptor.float())}
        vox = getattr(pc, "voxels", None)
        if vox is None:
            raise ValueError("the align stage needs a student that returns its voxel features (family vxp)")
        total = voxel_pixel_alignment(voxel_features=vox.tokens.float(), cells=vox.cells, depth=vox.depth.float(),
                                      in_image=vox.in_image, teacher_tokens=img.tokens.float(), grid=img.grid)
        return {"total": total}

    def state(self, epoch: int) -> dict[str, int | str]:
        i = self.index_at(epoch)
        return {"stage": i, "stage_name": self.stages[i].name, "stage_epochs": list(self.epochs)}


def stage_plan(*, recipe: str | None, epochs: int) -> StagePlan | None:
    """The plan of a staged recipe (None for every other recipe: one loss, every tower training)."""
    return StagePlan(recipe=recipe, epochs=epochs) if recipe in STAGED_RECIPES else None


def check_resumed(plan: StagePlan, saved: dict | None, *, epoch: int) -> None:
    """A checkpoint's stage record must be what the plan gives its epoch (else the config changed)."""
    if saved is None:
        return
    expected = plan.state(epoch)
    if int(saved.get("stage", -1)) != expected["stage"] or list(saved.get("stage_epochs", [])) != expected[
            "stage_epochs"]:
        raise ValueError(f"the checkpoint was in stage {saved.get('stage_name')!r} of epochs "
                         f"{saved.get('stage_epochs')}, this config puts epoch {epoch} in "
                         f"{expected['stage_name']!r} of {expected['stage_epochs']}")
