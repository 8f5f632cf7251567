# The paper's token-count ablation (Tab. 5): number of 3D tokens (FPS centres) x saliency off / on.
# Trained as the paper's ablations were: on the query frames only (one every 3 m, ~1/4 of the pairs).
name: paper-tokens
description: "Paper Tab. 5: number of point tokens (512 ... 4096) x saliency-guided NetVLAD off / on"
base:
  preset: small
  data: {path: data/synth, train_frames: queries}
seeds: [0, 1, 2]
baseline: point_tokens=3072,saliency=on
switches:
  Attn: model.saliency
grid:
  model.point_tokens: [512, 1024, 2048, 3072, 4096]
  model.saliency: [false, true]
reference:
  source: "paper Tab. 5 (KITTI-360 urban, 1/4 of the training data, single runs; 332 queries: 1 query = 0.3 R@1 points; max F1 as the paper defines it)"
  values:
    point_tokens=512,saliency=off:  {recall@1: 54.52, recall@5: 74.10, recall@20: 93.37, max_f1: 0.71}
    point_tokens=512,saliency=on:   {recall@1: 63.25, recall@5: 78.61, recall@20: 92.47, max_f1: 0.77}
    point_tokens=1024,saliency=off: {recall@1: 56.93, recall@5: 77.41, recall@20: 90.66, max_f1: 0.73}
    point_tokens=1024,saliency=on:  {recall@1: 64.46, recall@5: 79.22, recall@20: 93.98, max_f1: 0.78}
    point_tokens=2048,saliency=off: {recall@1: 62.95, recall@5: 80.12, recall@20: 95.18, max_f1: 0.77}
    point_tokens=2048,saliency=on:  {recall@1: 64.76, recall@5: 79.22, recall@20: 92.47, max_f1: 0.79}
    point_tokens=3072,saliency=off: {recall@1: 64.16, recall@5: 76.51, recall@20: 92.47, max_f1: 0.78}
    point_tokens=3072,saliency=on:  {recall@1: 66.27, recall@5: 78.92, recall@20: 93.07, max_f1: 0.80}
    point_tokens=4096,saliency=off: {recall@1: 58.43, recall@5: 69.88, recall@20: 92.47, max_f1: 0.73}
    point_tokens=4096,saliency=on:  {recall@1: 56.93, recall@5: 73.19, recall@20: 89.16, max_f1: 0.74}
