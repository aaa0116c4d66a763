# reproduce-paper-smoke.yaml shrunk until it runs on 2 CPU cores in ~10 min: the SAME ResNet-50 pretext/downstream configs
# (pretext-paper.yaml, downstream-paper.yaml) on a tiny world, 2 pretext steps, 1 downstream epoch, device cpu.
# It checks that the paper-scale grid's cells all run (not what they score):
#   vanp-eval reproduce --config reproduce-paper-smoke-cpu --out runs/reproduce-paper-smoke-cpu --threads 2
world: {train_worlds: 3, val_worlds: 1, test_worlds: 2, ticks: 40, test_ticks: 30, data_seed: 1}
seeds: [0]
pretext:
  config: pretext-paper.yaml
  overrides: [run.device=cpu, optim.epochs=1, optim.warmup_epochs=0, optim.batch_size=16, run.max_steps=2, data.num_workers=0, run.amp=false]
downstream:
  config: downstream-paper.yaml
  overrides: [optim.epochs=1, run.device=cpu, optim.batch_size=32]
finetune_overrides: []
imagenet_weights: null
table1: {encoders: [random, imagenet, vanp], frames: [single, multi], modes: [frozen, finetune]}
table2: {lam: [0.0, 0.3, 0.7, 1.0], goal_in: true, no_augment: true, barlowtwins: true}
explain_windows: 16
n_boot: 200
