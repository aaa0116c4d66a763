#!/usr/bin/env bash
# Quick artifacts for the `vanp-eval drive` baseline table (docs/drive.md): a VANP-frozen and a
# random-frozen policy of the same (tiny, --quick) sizes on the same world data, and the learned
# goal-only policy (a checkpoint: goal-only models are not exported to ONNX, so it drives in-process).
# These are QUICK models (4 worlds x 32 ticks, 2 epochs): smoke baselines, not the product's model.
#   bash bench/drive_baselines.sh [OUT_DIR]          (default: artifacts/drive-baselines)
set -euo pipefail
OUT=${1:-artifacts/drive-baselines}
BIN=${BIN:-.venv/bin}
mkdir -p "$OUT"
# 1. VANP-frozen (quick): world data -> pretext -> frozen-encoder policy -> ONNX.
"$BIN/vanp-train" default-model --quick --out "$OUT/vanp-frozen" --work "$OUT/work" --threads 1
DATA="$OUT/work/data"
SMALL=(model.encoder.backbone=small model.encoder.small_width=4 model.encoder.embed_dim=16 model.encoder.n_layers=1
       model.encoder.n_heads=2 model.encoder.ff_dim=32)
QUICK=(optim.epochs=2 optim.batch_size=8 data.curate=false model.head_hidden=32 run.seed=0)
# 2. random-frozen: the same sizes, encoder never trained.
"$BIN/vanp-train" downstream --config training/configs/downstream-cpu.yaml data.root="$DATA" run.runs_dir="$OUT/runs" \
    run.name=random-frozen model.init=random model.mode=frozen "${SMALL[@]}" "${QUICK[@]}"
"$BIN/vanp-export" --checkpoint "$OUT/runs/random-frozen/checkpoints/policy.safetensors" --data "$DATA" \
    --out "$OUT/random-frozen"
# 3. learned goal-only policy (checkpoint).
"$BIN/vanp-train" downstream --config training/configs/downstream-goal-only.yaml data.root="$DATA" \
    run.runs_dir="$OUT/runs" run.name=goal-only "${QUICK[@]}"
echo "built: $OUT/vanp-frozen $OUT/random-frozen $OUT/runs/goal-only/checkpoints/policy.safetensors"
