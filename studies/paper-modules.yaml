# The paper's module ablation (Li et al. 2025, Tab. 4): the SphereCNN tokenizer, saliency-guided
# NetVLAD ("Attn"), and the Euclidean / hyperbolic relation-consistency losses, switched on one by one.
# Trained as the paper's ablations were: on the query frames only (one every 3 m, ~1/4 of the pairs).
name: paper-modules
description: "Paper Tab. 4: SphereCNN tokenizer, saliency-guided NetVLAD (Attn), Euclidean and hyperbolic relation losses"
base:
  preset: small
  data: {path: data/synth, train_frames: queries}
seeds: [0, 1, 2]
baseline: none
switches:
  SphereCNN: model.image_tokenizer=spherical
  Attn: model.saliency
  Euc: loss.euc_weight
  Hyp: loss.hyp_weight
rows:
  none:         {model.saliency: false, loss.euc_weight: 0, loss.hyp_weight: 0}
  SphereCNN:    {model.image_tokenizer: spherical, model.saliency: false, loss.euc_weight: 0, loss.hyp_weight: 0}
  Attn:         {model.saliency: true,  loss.euc_weight: 0, loss.hyp_weight: 0}
  Euc:          {model.saliency: false, loss.euc_weight: 1, loss.hyp_weight: 0}
  Hyp:          {model.saliency: false, loss.euc_weight: 0, loss.hyp_weight: 2}
  Attn+Euc:     {model.saliency: true,  loss.euc_weight: 1, loss.hyp_weight: 0}
  Attn+Hyp:     {model.saliency: true,  loss.euc_weight: 0, loss.hyp_weight: 2}
  Attn+Euc+Hyp: {model.saliency: true,  loss.euc_weight: 1, loss.hyp_weight: 2}
reference:
  source: "paper Tab. 4 (KITTI-360 urban, 1/4 of the training data, single runs; 332 queries: 1 query = 0.3 R@1 points; max F1 as the paper defines it)"
  values:
    none:         {recall@1: 64.16, recall@5: 76.51, recall@20: 92.47, max_f1: 0.78}
    SphereCNN:    {recall@1: 60.84, recall@5: 78.31, recall@20: 92.77, max_f1: 0.75}
    Attn:         {recall@1: 66.27, recall@5: 78.92, recall@20: 93.07, max_f1: 0.80}
    Euc:          {recall@1: 65.96, recall@5: 80.42, recall@20: 96.08, max_f1: 0.79}
    Hyp:          {recall@1: 64.16, recall@5: 77.71, recall@20: 92.17, max_f1: 0.79}
    Attn+Euc:     {recall@1: 68.98, recall@5: 81.02, recall@20: 93.67, max_f1: 0.81}
    Attn+Hyp:     {recall@1: 68.07, recall@5: 79.52, recall@20: 94.58, max_f1: 0.81}
    Attn+Euc+Hyp: {recall@1: 69.28, recall@5: 81.63, recall@20: 93.98, max_f1: 0.82}
tune:
  objective: val/recall@1
  n_trials: 40
  space:
    loss.euc_weight: {low: 0.01, high: 10, log: true}
    loss.hyp_weight: {low: 0.01, high: 10, log: true}
    loss.temperature: {low: 0.01, high: 0.5, log: true}
  rows: [Attn+Euc+Hyp]
