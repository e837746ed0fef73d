#!/usr/bin/env bash
# Indoor dataset v1: window 20 x 0.25 m, the indoor split of sim/styles.py, SLAM-annotated.
# SEED=1: with --seed 0 one training mission (an apartment) found no flight and the writer stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/indoor_v1}
.venv/bin/vgf-sim dataset --out "$OUT" --train-seqs 240 --val-seqs 40 --test-seqs 50 \
  --window-cell 0.25 --train-styles indoor_office indoor_apartment indoor_warehouse indoor_hall \
  --val-styles indoor_office indoor_apartment indoor_warehouse indoor_hall \
  --test-styles indoor_office indoor_apartment indoor_warehouse indoor_hall indoor \
  --train-disturb 0.1 0.6 --val-disturb 0.3 --test-disturb 0.3 --mission-share 0.5 --seed ${SEED:-1} --workers 1 --no-progress
.venv/bin/python -m pipeline.annotate "$OUT" --workers 1 --tracker.window.cell 0.25 \
  --tracker.min-depth-m 0.2 --tracker.max-sigma-publish-m 0.3
echo "$(date -u +%FT%TZ) dataset done"
