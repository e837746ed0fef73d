#!/usr/bin/env bash
# The navigation fine-tune of the shipped lite VGF-Net (issue 8) and its RGB-D sibling.
#
# Starts from the street-flight model of models/train_lite.sh ($BASE, runs/lite/full/final.pt) and goes
# on training it on street flights (data/ds_v1, SLAM keypoints) plus mission flights (pipeline.missions:
# the path planned on the prior, flown up to a building the prior lacks; keypoints simulated from
# depth), then derives the RGB-D model from it. About 2 hours on 2 CPU cores, most of it while other
# jobs shared them. Every training command resumes from its run folder's last.pt.
#
#   BASE=runs/lite/full/final.pt RUNS=runs/nav bash models/train_nav.sh
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PY:-.venv/bin/python}
BASE=${BASE:-runs/lite/full/final.pt}
RUNS=${RUNS:-runs/nav}
COMMON=(--data data/ds_v1 --keypoints auto --optim adam --lr-drop-at 0.75 --batch-size 4 --threads 1
        --cache-shards --no-progress --max-val-seqs 40 --log-every 10 --resume)
mkdir -p "$RUNS"

# 1. two mission datasets (400 training sequences each; about 2-3 min each)
[ -f data/ds_m1/manifest.json ] && grep -q '"complete": true' data/ds_m1/manifest.json || \
  "$PY" -m pipeline.cli dataset --out data/ds_m1 --train-seqs 400 --val-seqs 40 --test-seqs 0 --mission-share 1.0 \
    --seed 1 --workers 2 --no-progress
[ -f data/ds_m2/manifest.json ] && grep -q '"complete": true' data/ds_m2/manifest.json || \
  "$PY" -m pipeline.cli dataset --out data/ds_m2 --train-seqs 400 --val-seqs 0 --test-seqs 0 --mission-share 1.0 \
    --seed 2 --workers 2 --no-progress

# 2. RGB: 8 epochs on ds_v1 + ds_m1 from the base model, then 6 more with ds_m2 added
"$PY" -m pipeline.train "${COMMON[@]}" --extra-train data/ds_m1 --model-config "$(dirname "$BASE")/config.json" \
  --init "$BASE" --lr 5e-4 --epochs 8 --seed 0 --out "$RUNS/rgb_1" > "$RUNS/rgb_1.log" 2>&1
"$PY" -m pipeline.train "${COMMON[@]}" --extra-train data/ds_m1 data/ds_m2 \
  --model-config "$RUNS/rgb_1/config.json" --init "$RUNS/rgb_1/final.pt" --lr 3e-4 --epochs 6 --seed 3 \
  --out "$RUNS/rgb" > "$RUNS/rgb.log" 2>&1

# 3. RGB-D: the RGB model of step 2's first stage with a depth channel (starting at zero), 6 epochs
"$PY" - "$RUNS/rgb_1/config.json" "$RUNS/config_rgbd.json" <<'EOF'
import json, sys
c = json.load(open(sys.argv[1])); c["depth"] = True
json.dump(c, open(sys.argv[2], "w"), indent=2)
EOF
"$PY" -m pipeline.train "${COMMON[@]}" --extra-train data/ds_m1 --model-config "$RUNS/config_rgbd.json" \
  --init "$RUNS/rgb_1/final.pt" --lr 5e-4 --epochs 6 --seed 2 --out "$RUNS/rgbd" > "$RUNS/rgbd.log" 2>&1

# 4. export both, Table 2 with the street-flight ablations of train_lite.sh and the two shipped models
"$PY" -m pipeline.export --checkpoint "$RUNS/rgb/final.pt" --out models/vgfnet_lite_v1.onnx --data data/ds_v1
"$PY" -m pipeline.export --checkpoint "$RUNS/rgbd/final.pt" --out models/vgfnet_lite_rgbd.onnx
cp "$RUNS/rgb/config.json" models/vgfnet_lite_v1.config.json
cp "$RUNS/rgb/args.json" models/vgfnet_lite_v1.train_args.json
cp "$RUNS/rgbd/config.json" models/vgfnet_lite_rgbd.config.json
cp "$RUNS/rgbd/args.json" models/vgfnet_lite_rgbd.train_args.json
L=$(dirname "$(dirname "$BASE")")   # the train_lite.sh run folder (its ablations)
"$PY" -m pipeline.evaluate --data data/ds_v1 --keypoints slam --threads 1 \
  --model visual_only=$L/visual_only/final.pt --model fusion=$L/fusion/final.pt \
  --model fusion_memory=$L/fusion_memory/final.pt --model fusion_memory_exchange=$L/fusion_memory_exchange/final.pt \
  --model full=$L/full/final.pt --onnx v1=models/vgfnet_lite_v1.onnx --onnx shipped_rgbd=models/vgfnet_lite_rgbd.onnx \
  --out "$RUNS/eval" --json "$RUNS/eval/table2.json"
cp "$RUNS/eval/table2.md" "$RUNS/eval/table2.csv" "$RUNS/eval/table2.json" docs/results/
echo "$(date -u +%FT%TZ) done: models/vgfnet_lite_v1.onnx, models/vgfnet_lite_rgbd.onnx"
