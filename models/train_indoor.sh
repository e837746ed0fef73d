#!/usr/bin/env bash
# Train the indoor VGF-Net models (RGB, then RGB-D) on the indoor dataset, export them to ONNX and
# evaluate Table 2 indoor (L1 and within 0.5 / 1 / 2 m) on the test split.
#
#   bash models/indoor_dataset.sh               # data/indoor_v1: 240 / 40 / 50 sequences, window 20 x 0.25 m
#   DATA=data/indoor_v1 RUNS=runs/indoor bash models/train_indoor.sh
#
# Each training run resumes from its run folder's last.pt, so the script can be re-run after an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data/indoor_v1}
RUNS=${RUNS:-runs/indoor}
EPOCHS=${EPOCHS:-10}
KP=${KP:-depth-sim}           # keypoints the model trains on (slam once vgf-annotate has run)
PY=${PY:-.venv/bin/python}
COMMON=(--data "$DATA" --keypoints "$KP" --optim adam --lr 1e-3 --lr-drop-at 0.75 --batch-size 4 --threads 1
        --under-weight 2.0 --cache-shards --no-progress --seed 0 --max-val-seqs 20 --log-every 10 --resume)

train() {  # name model-config
  echo "$(date -u +%FT%TZ) train $1 ($EPOCHS epochs)"
  "$PY" -m pipeline.train "${COMMON[@]}" --model-config "$2" --epochs "$EPOCHS" --out "$RUNS/$1" > "$RUNS/$1.log" 2>&1
  "$PY" -m pipeline.export --checkpoint "$RUNS/$1/final.pt" --out "models/vgfnet_lite_$1.onnx" --data "$DATA" \
    --keypoints "$KP"
  cp "$RUNS/$1/config.json" "models/vgfnet_lite_$1.config.json"
  cp "$RUNS/$1/args.json" "models/vgfnet_lite_$1.train_args.json"
}

mkdir -p "$RUNS"
[ "${SKIP_RGB:-0}" = 1 ] || train indoor models/config_lite_indoor.json
[ "${SKIP_RGBD:-0}" = 1 ] || train indoor_rgbd models/config_lite_indoor_rgbd.json
echo "$(date -u +%FT%TZ) trained"
