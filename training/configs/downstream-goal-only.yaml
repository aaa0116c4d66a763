# Baseline: sees no images; goal MLP on the polar goal -> head. Same optimizer and schedule (50 epochs).
#   vanp-train downstream --config training/configs/downstream-goal-only.yaml data.root=data/sim
model:
  kind: goal-only
  goal_dim: 64
  head_hidden: 256
optim:
  lr: 5.0e-4
  batch_size: 64
run:
  name: goal-only
