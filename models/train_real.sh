#!/usr/bin/env bash
# Real cities in training (issue 16): the shipped RGB model models/vgfnet_lite.onnx. Fine-tunes the
# first shipped model (models/vgfnet_lite_v1.onnx, models/train_nav.sh) on procedural flights plus five
# real cities, always evaluating a city on a model that never saw it (two folds of held-out cities),
# then train the same recipe on all five and evaluate everything.
#
#   REAL=../shared/data/real bash models/train_real.sh      (about 60 minutes on 2 CPU cores)
#
# Every step resumes: datasets that exist are kept, training resumes from its run folder's last.pt.
# Data (vgf-sim dataset, from the JSON configs written below): data/real_test (20 test sequences per
# city at 30% wrong cells, SLAM-annotated), data/rt_<city> (40 training sequences per city, half of them
# mission flights, 10-60% wrong cells, keypoints simulated from depth), data/proc_train (200 procedural
# training sequences, half missions), data/val_proc (20 validation sequences of irregular_hills).
set -euo pipefail
cd "$(dirname "$0")/.."

REAL=${REAL:-../shared/data/real}
RUNS=${RUNS:-runs/real}
PY=${PY:-.venv/bin/python}
KEEP=${KEEP:-4}        # --keep-weight of the right prior cells (1 = the paper's L1)
EPOCHS=${EPOCHS:-8}
CITIES=(alexandria tokyo autzen montpellier ingolstadt)
FOLD_A=(tokyo autzen montpellier)      # trained on in fold A (held out: alexandria, ingolstadt)
FOLD_B=(alexandria ingolstadt)         # trained on in fold B (held out: tokyo, autzen, montpellier)
mkdir -p "$RUNS/cfg"

"$PY" - "$REAL" "$RUNS/cfg" <<'EOF'
import json, sys
real, out = sys.argv[1], sys.argv[2]
ext = {
    "alexandria": {"path": f"{real}/alexandria_ndsm/hag.tif",
                   "options": {"footprints": f"{real}/alexandria_ndsm/buildings.geojson"}},
    "tokyo": {"path": f"{real}/tokyo_ota_plateau_citygml/53392642_bldg_6697_op2.gml", "options": {"res": 2.0}},
    "autzen": {"path": f"{real}/autzen_lidar/autzen_trim.laz", "options": {"res": 2.0}},
    "montpellier": {"path": f"{real}/montpellier_lidarhd", "options": {"res": 2.0}},
    "ingolstadt": {"path": f"{real}/ingolstadt_lod3_citygml", "options": {"res": 2.0}},
}
base = {"external": ext, "workers": 1, "progress": False}
cfgs = {"real_test": dict(base, out="data/real_test", train_seqs=0, val_seqs=0, test_seqs=100,
                          test_disturb=[0.3], test_styles=list(ext), seed=16)}
for i, c in enumerate(ext):
    cfgs[f"rt_{c}"] = dict(base, out=f"data/rt_{c}", train_seqs=40, val_seqs=0, test_seqs=0,
                           train_disturb=[0.1, 0.6], train_styles=[c], mission_share=0.5, seed=100 + i)
for name, c in cfgs.items():
    with open(f"{out}/{name}.json", "w") as f:
        json.dump(c, f, indent=1)
EOF

dataset() {  # name [vgf-sim dataset options...]
  local name=$1; shift
  [ -f "data/$name/manifest.json" ] && return 0
  echo "$(date -u +%FT%TZ) dataset $name"
  "$PY" -m pipeline.cli dataset "$@"
}
dataset real_test --config "$RUNS/cfg/real_test.json"
for c in "${CITIES[@]}"; do dataset "rt_$c" --config "$RUNS/cfg/rt_$c.json"; done
dataset proc_train --out data/proc_train --train-seqs 200 --val-seqs 0 --test-seqs 0 --mission-share 0.5 \
  --train-disturb 0.1 0.6 --workers 1 --seed 7 --no-progress
dataset val_proc --out data/val_proc --train-seqs 0 --val-seqs 20 --test-seqs 0 --val-disturb 0.3 \
  --workers 1 --seed 0 --no-progress
"$PY" -m pipeline.annotate data/real_test           # skips shards that have their SLAM sidecar

COMMON=(--data data/val_proc --init models/vgfnet_lite_v1.onnx --optim adam --lr 3e-4 --lr-drop-at 0.75
        --epochs "$EPOCHS" --keep-weight "$KEEP" --batch-size 4 --threads 1 --cache-shards --no-progress
        --seed 16 --max-val-seqs 20 --log-every 10 --resume)
extra() { local out=(data/proc_train); for c in "$@"; do out+=("data/rt_$c"); done; echo "${out[@]}"; }
train() {  # run-name cities...
  local name=$1; shift
  echo "$(date -u +%FT%TZ) train $name on procedural + $*"
  # shellcheck disable=SC2046
  "$PY" -m pipeline.train "${COMMON[@]}" --out "$RUNS/$name" --extra-train $(extra "$@") > "$RUNS/$name.log" 2>&1
}
train foldA "${FOLD_A[@]}" &
train foldB "${FOLD_B[@]}" &
wait
train all "${CITIES[@]}"

for m in foldA foldB all; do
  "$PY" -m pipeline.export --checkpoint "$RUNS/$m/final.pt" --out "$RUNS/$m.onnx" --data data/real_test
done
cp "$RUNS/all.onnx" models/vgfnet_lite.onnx
cp "$RUNS/all.onnx.json" models/vgfnet_lite.onnx.json
cp "$RUNS/all/config.json" models/vgfnet_lite.config.json
cp "$RUNS/all/args.json" models/vgfnet_lite.train_args.json
ONNX=(--onnx v1=models/vgfnet_lite_v1.onnx --onnx foldA="$RUNS/foldA.onnx" --onnx foldB="$RUNS/foldB.onnx"
      --onnx all="$RUNS/all.onnx")
"$PY" -m pipeline.evaluate --data data/real_test --keypoints slam "${ONNX[@]}" --out "$RUNS/eval_real" \
  --json "$RUNS/eval_real/table2.json"
"$PY" -m pipeline.evaluate --data data/ds_v1 --keypoints slam "${ONNX[@]}" --out "$RUNS/eval_ds_v1" \
  --json "$RUNS/eval_ds_v1/table2.json"
echo "$(date -u +%FT%TZ) done: models/vgfnet_lite.onnx; held-out rows: foldA on alexandria, ingolstadt; foldB on tokyo, autzen, montpellier"
