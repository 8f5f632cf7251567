# Where the released code differs from the paper (METHOD.md): each row switches one behaviour to
# the released code's; the last row switches all of them. The paper's behaviour is the baseline.
name: paper-vs-code
description: "The paper's method against the released code's variants: InfoNCE form, relation loss, saliency form, point class token"
base:
  preset: small
  data: {path: data/synth}
seeds: [0, 1, 2]
baseline: paper
rows:
  paper: {}
  infonce-joint:      {loss.infonce: joint}
  infonce-symmetric:  {loss.infonce: symmetric}
  relation-code:      {loss.euc_relation: distance, loss.relation_loss: smooth_l1}
  weights-code:       {loss.euc_weight: 0, loss.hyp_weight: 0, loss.angle_weight: 2}
  saliency-code:      {model.saliency_source: code_proxy, model.saliency_heads: sum, model.saliency_weighting: sigmoid,
                       model.point_cls_token: true, model.aggregate_cls: true}
  point-cls-token:    {model.point_cls_token: true}
  code:
    model: {saliency_source: code_proxy, saliency_heads: sum, saliency_weighting: sigmoid, point_cls_token: true,
            aggregate_cls: true, image_token_l2: true, point_tokenizer_l2: true}
    loss: {infonce: joint, euc_relation: distance, relation_loss: smooth_l1, euc_weight: 0, hyp_weight: 0,
           angle_weight: 2}
