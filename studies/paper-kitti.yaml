# The paper's Tab. 3 (KITTI 00, 2D -> 3D) as rows: AE-Spherical, Cattaneo et al. (ICRA 2020), VXP (3DV 2025)
# and SaliencyI2PLoc, each trained as published (METHOD.md sections 8b and 9):
#   AE-Spherical    SphereResNet-18 + SE + NetVLAD | PointNetVLAD, triplet loss, its recipe
#   Cattaneo        VGG16 teacher (batch-hard triplets over the poses), then the voxel / sparse-3-D-conv
#                   student regressing the frozen teacher's descriptor (train.recipe=cattaneo: 2 stages)
#   VXP             ViT teacher (triplets), then the sparse student aligned voxel-to-pixel through the
#                   camera intrinsics (model.vxp_intrinsics), then regressing the descriptor (3 stages)
#   SaliencyI2PLoc  the method, InfoNCE + relation terms
# The staged recipes split train.epochs in the published proportions (100 / 50 and 100 / 30 / 50):
# at 4 epochs Cattaneo is 3 + 1, VXP 2 + 1 + 1 (orchestrator/train/stages.py).
#
# THIS FILE IS THE CPU-SCALE VARIANT: tiny preset widths on the synthetic world (data/synth), the same
# 4 epochs for every row, one seed. It is not Tab. 3's protocol: `data prepare kitti` does not yet write
# the KITTI split of the paper (train 03-10, evaluate 00, image_2 + raw scans, VXP's query boxes and
# positives); when it does, point data.path at it and use --preset paper (model.point_tokens 16384 for
# the voxel families: their cloud is the FPS subsample, 10,000 voxels at most as published).
# The voxel families see the synthetic panorama resized to the tiny 64 x 128 (a perspective camera in
# the paper); their voxel ranges assume a KITTI-like sensor frame (x forward, y left, z up).
name: paper-kitti
description: "Paper Tab. 3 rows at CPU scale: AE-Spherical, Cattaneo et al., VXP, SaliencyI2PLoc (tiny preset, synthetic world, 4 epochs each)"
base:
  preset: tiny
  data: {path: data/synth}
  train: {epochs: 4}
seeds: [0]
baseline: SaliencyI2PLoc
rows:
  AE-Spherical:
    model: {family: ae_spherical, group_size: 1, point_tokens: 2048}
    loss: {kind: triplet, triplet_anchors: 384}
    train: {recipe: ae_spherical, batch_size: 4}
  Cattaneo:
    model: {family: cattaneo, group_size: 1, point_tokens: 2048}
    train: {recipe: cattaneo, batch_size: 8}
  VXP:
    model: {family: vxp, group_size: 1, point_tokens: 2048}
    train: {recipe: vxp, batch_size: 8}
  SaliencyI2PLoc: {}
reference:
  source: >-
    paper Tab. 3 (KITTI sequence 00, 2D->3D; single runs; recall@N in percent). METHOD.md section 9.
    The Cattaneo et al. and VXP rows are the paper's runs of the VXP code's implementations.
  values:
    AE-Spherical:   {recall@1: 24.18, recall@5: 42.53, recall@20: 68.48, max_f1: 0.39}
    Cattaneo:       {recall@1: 22.32, recall@5: 27.43, recall@20: 44.79, max_f1: 0.27}
    VXP:            {recall@1: 41.01, recall@5: 45.02, recall@20: 63.00, max_f1: 0.40}
    SaliencyI2PLoc: {recall@1: 31.78, recall@5: 47.23, recall@20: 72.59, max_f1: 0.49}
