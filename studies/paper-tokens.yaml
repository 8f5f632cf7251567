# The paper's token-count ablation (Tab. 5): number of 3D tokens (FPS centres) x saliency off / on.
# The paper prints this table as a plot without exact numbers per cell, so no reference values here.
name: paper-tokens
description: "Paper Tab. 5: number of point tokens (512 ... 4096) x saliency-guided NetVLAD off / on"
base:
  preset: small
  data: {path: data/synth}
seeds: [0, 1, 2]
baseline: point_tokens=3072,saliency=on
switches:
  Attn: model.saliency
grid:
  model.point_tokens: [512, 1024, 2048, 3072, 4096]
  model.saliency: [false, true]
