#!/bin/bash
# The Table II ablations at the budget of the shipped model's first run (`cpu-warmup`, 600 steps of
# plain warps): RAFT's CNN feature encoder, and no keypoints loss. Compare them with the shipped
# model's warm-up checkpoint ($OUT/warmup); rerun to resume.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/train/kadfp_cpu}
THREADS=${THREADS:-2}
DATA=(data/train/sim/images ../shared/data/real/sacre_coeur)
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-warmup --encoder cnn --out "$OUT/warmup_cnn" \
  --data "${DATA[@]}" --threads "$THREADS"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-warmup --no-kp-loss --out "$OUT/warmup_nokp" \
  --data "${DATA[@]}" --threads "$THREADS"
