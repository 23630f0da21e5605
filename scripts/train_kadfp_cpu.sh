#!/bin/bash
# Train the shipped KADFP where no GPU is lent, in five runs (the `cpu-warmup`, `cpu`, `cpu-long`, `cpu-extra` and
# `cpu-more` presets, 9,400 steps in all; the last spans sessions); rerun to resume any of them from its last
# checkpoint (every 50 steps). The shipped weights are `rephoto train export data/train/kadfp_cpu/more/checkpoint.pt`.
# Data: simulator renders and pairs (made once) plus the Sacre Coeur photos (Strecha is kept out: it is a benchmark).
# Extra arguments go to every run: the Table II ablations at the shipped budget are
#   OUT=data/train/kadfp_cnn scripts/train_kadfp_cpu.sh --encoder cnn
#   OUT=data/train/kadfp_nokp scripts/train_kadfp_cpu.sh --no-kp-loss
# (about 5 h each on the 2-core CPU; rerun to resume, across sessions).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/train/kadfp_cpu}
THREADS=${THREADS:-2}
[ -f data/train/sim/simpairs.json ] || .venv/bin/rephoto sim pairs --out data/train/sim --pairs-per-viewpoint 6
mkdir -p "$OUT"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-warmup --out "$OUT/warmup" \
  --data data/train/sim/images ../shared/data/real/sacre_coeur --threads "$THREADS" "$@"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu --out "$OUT/main" --init "$OUT/warmup/checkpoint.pt" \
  --data data/train/sim ../shared/data/real/sacre_coeur --threads "$THREADS" "$@"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-long --out "$OUT/long" --init "$OUT/main/checkpoint.pt" \
  --data data/train/sim ../shared/data/real/sacre_coeur --threads "$THREADS" "$@"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-extra --out "$OUT/extra" --init "$OUT/long/checkpoint.pt" \
  --data data/train/sim ../shared/data/real/sacre_coeur --threads "$THREADS" "$@"
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-more --out "$OUT/more" --init "$OUT/extra/checkpoint.pt" \
  --data data/train/sim ../shared/data/real/sacre_coeur --threads "$THREADS" "$@"
