# Baseline: always predicts the mean normalized action sequence of the training windows (no training).
#   vanp-train downstream --config training/configs/downstream-mean-trajectory.yaml data.root=data/sim
model:
  kind: mean-trajectory
run:
  name: mean-trajectory
