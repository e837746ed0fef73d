#!/usr/bin/env bash
# Table 3's indoor columns: every method on the indoor test styles (the four families at the test seeds
# 9000-9005 and the held-out first floor plan), 0.5 m flights, 30% disturbed priors, the indoor models
# with their 0.25 m window. EPISODES per style (n = 5 x EPISODES per method in the pooled column).
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-24}
OUT=${OUT:-runs/indoor/table3}
METHODS=${METHODS:-true_map prior depth_true depth_noisy kp_fusion kp_carve vgf_rgb vgf_rgbd}
# shellcheck disable=SC2086
.venv/bin/python -m pipeline.navigate --styles indoor_office indoor_apartment indoor_warehouse indoor_hall indoor \
  --episodes "$EPISODES" --cities 6 --methods $METHODS \
  --model-rgb models/vgfnet_lite_indoor.onnx --model-rgbd models/vgfnet_lite_indoor_rgbd.onnx --model-cell 0.25 \
  --out "$OUT" --json "$OUT/table3.json" --log-level WARNING
