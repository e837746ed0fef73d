#!/usr/bin/env bash
# Train the shipped lite VGF-Net and the paper's four ablations, export the full model to ONNX and
# evaluate everything (Table 2 on the test styles + the sensitivity curve).
#
# About 45 minutes on 2 CPU cores (full and fusion_memory_exchange 22 min each, the rest 5-7 min): two
# training streams of one thread each
# (stream 1: full; stream 2: fusion_memory_exchange, fusion_memory, fusion, visual_only). Every command resumes from
# its run folder's last.pt, so the script can be re-run after an interruption.
#
#   DATA=data/ds_v1 RUNS=runs/lite bash models/train_lite.sh    (needs SLAM sidecars: vgf-annotate data/ds_v1)
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data/ds_v1}
RUNS=${RUNS:-runs/lite}
EPOCHS=${EPOCHS:-20}            # full model and the VG ablation (the shipped model: 20)
ABL_EPOCHS=${ABL_EPOCHS:-20}    # the other ablations (shipped: 20)
PY=${PY:-.venv/bin/python}
COMMON=(--data "$DATA" --keypoints slam --size lite --optim adam --lr 1e-3 --lr-drop-at 0.75 --batch-size 4 --threads 1
        --cache-shards --no-progress --seed 0 --max-val-seqs 40 --log-every 10 --resume)

mkdir -p "$RUNS"
train() {  # variant epochs
  echo "$(date -u +%FT%TZ) train $1 ($2 epochs)"
  "$PY" -m pipeline.train "${COMMON[@]}" --variant "$1" --epochs "$2" --out "$RUNS/$1" \
    > "$RUNS/$1.log" 2>&1
}

(
  train full "$EPOCHS"
) &
(
  train fusion_memory_exchange "$EPOCHS"
  train fusion_memory "$ABL_EPOCHS"
  train fusion "$ABL_EPOCHS"
  train visual_only "$ABL_EPOCHS"
) &
wait

"$PY" -m pipeline.export --checkpoint "$RUNS/full/final.pt" --out models/vgfnet_lite.onnx --data "$DATA"
cp "$RUNS/full/config.json" models/vgfnet_lite.config.json
cp "$RUNS/full/args.json" models/vgfnet_lite.train_args.json

"$PY" -m pipeline.evaluate --data "$DATA" --keypoints slam --threads 2 \
  --model visual_only="$RUNS/visual_only/final.pt" \
  --model fusion="$RUNS/fusion/final.pt" \
  --model fusion_memory="$RUNS/fusion_memory/final.pt" \
  --model fusion_memory_exchange="$RUNS/fusion_memory_exchange/final.pt" \
  --model full="$RUNS/full/final.pt" \
  --onnx shipped=models/vgfnet_lite.onnx \
  --out "$RUNS/eval" --json "$RUNS/eval/table2.json" --sensitivity --sens-seqs 30
cp "$RUNS/eval/table2.md" "$RUNS/eval/table2.csv" "$RUNS/eval/table2.json" "$RUNS/eval/sensitivity.csv" "$RUNS/eval/sensitivity.png" docs/results/
echo "$(date -u +%FT%TZ) done: models/vgfnet_lite.onnx, docs/results/table2.md"
