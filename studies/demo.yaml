# `make demo` / `i2ploc demo`: a small ablation on the synthetic world that finishes in minutes on
# 2 CPU cores (tiny preset, a few epochs), with rows whose results differ.
name: demo
description: "Demo: saliency and relation losses on the tiny preset (synthetic data)"
base:
  preset: tiny
  # the demo's world (written by `i2ploc demo` when absent; orchestrator/cli/demo.py sizes it):
  # 12 short training worlds (1,536 pairs), validation and test 2 long worlds each (one urban, one
  # highway; ~318 queries per split), so that data + 6 runs fit in 10 minutes on 2 CPU cores
  data: {path: data/demo, workers: 0}
  train: {epochs: 5}
seeds: [0, 1]
baseline: none
switches:
  Attn: model.saliency
  Euc: loss.euc_weight
  Hyp: loss.hyp_weight
rows:
  none:         {model.saliency: false, loss.euc_weight: 0, loss.hyp_weight: 0}
  Attn:         {model.saliency: true,  loss.euc_weight: 0, loss.hyp_weight: 0}
  Attn+Euc+Hyp: {model.saliency: true,  loss.euc_weight: 1, loss.hyp_weight: 2}
# `i2ploc tune demo --n-trials 8`: tune the relation-loss weights, the temperature and the ball's
# curvature of the full row on a tuning seed (1000, not a reporting seed), pruned by the median rule;
# `i2ploc tune best demo --write-row tuned` adds the result as a row repeated over the seeds above.
tune:
  objective: val/recall@1
  direction: maximize
  n_trials: 8
  rows: [Attn+Euc+Hyp]
  seeds: [1000]
  sampler: tpe
  sampler_seed: 0
  pruner: median
  space:
    loss.euc_weight: {low: 0.1, high: 10, log: true}
    loss.hyp_weight: {low: 0.1, high: 10, log: true}
    loss.temperature: {low: 0.02, high: 0.5, log: true}
    loss.hyp_curvature: {low: 0.01, high: 1.0, log: true}
