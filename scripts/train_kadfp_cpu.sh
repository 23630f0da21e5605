#!/bin/bash
# Train the KADFP `cpu` preset where no GPU is lent; rerun to resume from the last checkpoint (every 50 steps).
# Data: simulator pairs (rendered once) plus the Sacre Coeur photos (Strecha is kept out: it is a benchmark).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/train/kadfp_cpu}
[ -f data/train/sim/simpairs.json ] || .venv/bin/rephoto sim pairs --out data/train/sim --pairs-per-viewpoint 6
mkdir -p "$OUT"
exec nice -n 10 .venv/bin/rephoto train kadfp --preset cpu --out "$OUT" \
  --data data/train/sim ../shared/data/real/sacre_coeur --threads 2
