# The downstream policy at CPU size: the `small` CNN backbone with the sizes of pretext-cpu.yaml (a vanp:
# init takes its sizes from the pretext checkpoint anyway), trains in minutes on 2 CPU cores.
#   vanp-train downstream --config training/configs/downstream-cpu.yaml data.root=data/sim \
#       model.init=vanp:runs/pretext-cpu/checkpoints/encoder.safetensors model.mode=frozen
data:
  root: data/sim
  n_past: 6     # τP every window spans (model.n_frames <= this)
  n_future: 20  # τF: the (v, ω) steps the policy predicts
  goal_horizon: [20, 20]
model:
  kind: policy
  init: random
  mode: frozen
  frames: multi
  n_frames: 6
  goal_dim: 64
  head_hidden: 256
  encoder:
    backbone: small
    small_width: 16
    embed_dim: 128
    n_layers: 2
    n_heads: 4
    ff_dim: 256
    dropout: 0.1
    pool: grid  # as pretext-cpu.yaml (a vanp: init brings its own sizes anyway)
    pool_grid: [2, 3]
optim:
  lr: 5.0e-4
  batch_size: 64
  epochs: null  # the paper's schedule: 50, end-to-end (random init + finetune) 100
run:
  name: downstream-cpu
  runs_dir: runs
  # One intra-op thread: the steps are many small ops, and on shared/contended cores a second thread makes
  # every op wait for a descheduled partner (the first learning-claim run, docs/results.md, crawled at
  # ~1.5 s per step with two threads on loaded cores).
  threads: 1
