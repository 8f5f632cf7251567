# The paper's Tab. 2 at a CPU scale: SaliencyI2PLoc (all pairs and 1/4 of them) against the baselines it
# compares with (METHOD.md section 8), each trained with its own loss on the synthetic world:
#   AE-Spherical   SphereResNet-18 + SE + NetVLAD | PointNetVLAD, triplet loss (5 negatives > 40 m,
#                  1 positive <= 20 m, drawn afresh every epoch)
#   SCNN-Contrast  the same encoders with InfoNCE (the paper's test that the contrastive loss helps)
#   LIP-Loc        two CNN encoders (camera image | LiDAR range image), soft-target CLIP loss, T = 1
# CPU scale: tiny preset widths and the same training budget for every row, 4 epochs (base.train.epochs;
# the table compares methods, not budgets: before, the baselines had 3-4 epochs and SaliencyI2PLoc 10).
# Epochs, not a wall-clock budget: that would make the table depend on the machine's load. An
# AE-Spherical tuple is 7 frames, so its epochs draw 384 tuples (a quarter of the queries, afresh every
# epoch: loss.triplet_anchors); the baselines' encoders cost ~3-5x the tiny ViTs per frame. Estimated from
# the per-epoch times of BENCHMARKS.md: AE-Spherical ~7.6 min of one core per run, LIP-Loc ~5.5,
# SCNN-Contrast ~4.3, SaliencyI2PLoc ~1.3; ~20 min wall with 2 workers. The baselines read the FPS centres as their cloud (group_size 1; PointNetVLAD as published takes
# 4096 points, here 2048). LIP-Loc's encoder is the CPU-sized ResNet-18 of the tiny preset (the
# paper's: ResNet-50 or ViT-S/16, `model.lip_encoder`), and it sees the panorama: the synthetic world has
# no perspective camera, while the paper compares LIP-Loc on the perspective camera (image_00).
# SaliencyI2PLoc-1/4 trains on every 4th frame (data.train_frames: quarter; the paper's 1/4 are the 3 m
# query frames of a dense drive, but the synthetic world's training frames are already 4.5 m apart).
#
# "As published": the families' own optimisation is a recipe a row names (train.recipe, defined in
# orchestrator/config.py TRAIN_RECIPES; applied over the preset, under the row's own keys). The rows below
# keep the tiny preset's AdamW + cosine so that the study fits its CPU budget; a row trained as published
# adds one key, e.g. (2 more runs):
#   AE-Spherical-published:
#     model: {family: ae_spherical, group_size: 1, point_tokens: 2048}
#     loss: {kind: triplet, triplet_anchors: 384}
#     train: {recipe: ae_spherical, batch_size: 4}
#   ae_spherical = the image side (SphereResNet, SE, NetVLAD) by SGD lr 0.005, momentum 0.999, dampening 0.8,
#   weight decay 1e-3, StepLR 5 / 0.5; the point side (PointNetVLAD, Loupe) by its own Adam lr 1e-4, StepLR
#   2 / 0.8; no warm-up. SCNN-Contrast: the same recipe (METHOD.md names only its loss as different).
#   saliencyi2ploc = the paper preset's SGD + cosine (3 warm-up epochs) for a row at this scale.
#   The paper's scale besides: --preset paper, train {batch_size: 2, grad_accum: 64, epochs: 80} and
#   model.point_tokens 4096 for AE-Spherical. LIP-Loc has no recipe: METHOD.md gives no optimiser for it
#   (its loss, clip_soft at T = 1, is as published below); per-side rates and AdamW express one if known.
name: paper-baselines
description: "Paper Tab. 2: SaliencyI2PLoc (full, 1/4) vs AE-Spherical, SCNN-Contrast and LIP-Loc, each with its own loss, every row 4 epochs (tiny preset, synthetic world)"
base:
  preset: tiny
  data: {path: data/synth}
  train: {epochs: 4}  # every row: the same training budget
seeds: [0, 1]
baseline: SaliencyI2PLoc
rows:
  AE-Spherical:
    model: {family: ae_spherical, group_size: 1, point_tokens: 2048}
    loss: {kind: triplet, triplet_anchors: 384}
    train: {batch_size: 4}  # tuples of 7 frames: 28 frames per step
  SCNN-Contrast:
    model: {family: ae_spherical, group_size: 1, point_tokens: 2048}
  LIP-Loc:
    model: {family: lip_loc, group_size: 1, point_tokens: 2048}
    loss: {kind: clip_soft, temperature: 1.0}
  SaliencyI2PLoc-quarter: {data.train_frames: quarter}
  SaliencyI2PLoc: {}
reference:
  source: >-
    paper Tab. 2 (KITTI-360 evaluation sets, 2D->3D, urban; single runs; recall@N in percent). Highway, the
    same order R@1 / R@5 / R@20 / maxF1: AE-Spherical 10.64 / 22.28 / 45.30 / 0.31, SCNN-Contrast 22.77 /
    37.13 / 60.40 / 0.37, LIP-Loc 37.87 / 58.42 / 79.46 / 0.55 (perspective camera), SaliencyI2PLoc-1/4
    26.73 / 42.82 / 65.10 / 0.43, SaliencyI2PLoc 30.94 / 49.26 / 75.99 / 0.47
  values:
    AE-Spherical:           {recall@1: 41.57, recall@5: 60.54, recall@20: 79.52, max_f1: 0.59}
    SCNN-Contrast:          {recall@1: 60.24, recall@5: 69.58, recall@20: 85.84, max_f1: 0.75}
    LIP-Loc:                {recall@1: 64.46, recall@5: 79.52, recall@20: 91.27, max_f1: 0.79}
    SaliencyI2PLoc-quarter: {recall@1: 69.28, recall@5: 81.63, recall@20: 93.98, max_f1: 0.82}
    SaliencyI2PLoc:         {recall@1: 78.92, recall@5: 86.75, recall@20: 97.59, max_f1: 0.88}
