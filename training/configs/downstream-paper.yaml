# The paper's downstream setup: ResNet-50 ("VANP-50") + 512-d, 4-layer, 4-head history Transformer,
# AdamW lr 5e-4, 50 epochs (end-to-end 100). Needs a GPU for reasonable times.
#   vanp-train downstream --config training/configs/downstream-paper.yaml data.root=DIR \
#       model.init=vanp:runs/pretext-paper/checkpoints/encoder.safetensors model.mode=frozen
#   ImageNet baseline: model.init=imagenet model.encoder.imagenet_weights=/path/resnet50-11ad3fa6.pth
data:
  root: data/scand
  goal: paper  # the paper's local goal: the odometry position τF steps ahead (reproduction grid)
model:
  kind: policy
  init: random
  mode: frozen
  frames: multi
  encoder:
    backbone: resnet50
    embed_dim: 512
    n_layers: 4
    n_heads: 4
    ff_dim: 2048
    dropout: 0.1
    pool: avg  # the paper's ResNet: global average pooling
optim:
  lr: 5.0e-4
  batch_size: 2048
run:
  name: downstream-paper
  device: cuda
