#!/bin/bash
# Fine-tune KADFP on real training data where no GPU is lent (the `cpu-real` preset, 1,500 steps):
# the simulator pairs, the Sacre Coeur photos and Strecha's Herz-Jesus-P25 (posed pairs with real geometry for
# SED), with the camera model of rephoto/stage2/kadfp/sensor.py for lighting changes. The preset holds out
# Herz-Jesus-P8 (the same church as P25), entry-P10 and fountain-P11, which the benchmark scores; the checkpoint
# records the scenes it trained on (extra["train_scenes"]). Rerun to resume from the last checkpoint (every 50 steps).
# It starts from the weights of scripts/train_kadfp_cpu.sh (9,400 steps), shipped until commit 6a98fd4 and taken
# from git here (INIT=PATH for others); the weights shipped now are this run's export (weights/TRAINING.md).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-data/train/kadfp_real}
THREADS=${THREADS:-1}
INIT=${INIT:-data/train/kadfp_9400.pt}
[ -f "$INIT" ] || { mkdir -p "$(dirname "$INIT")"; git show 6a98fd4:rephoto/stage2/kadfp/weights/kadfp.pt > "$INIT"; }
[ -f data/train/sim/simpairs.json ] || .venv/bin/rephoto sim pairs --out data/train/sim --pairs-per-viewpoint 6
nice -n 10 .venv/bin/rephoto train kadfp --preset cpu-real --out "$OUT" --init "$INIT" \
  --data data/train/sim ../shared/data/real/sacre_coeur ../shared/data/real/strecha --threads "$THREADS" "$@"
