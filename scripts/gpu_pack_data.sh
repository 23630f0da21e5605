#!/bin/bash
# Pack the GPU training job's data into gpu_data/ (git-ignored; it travels to the GPU machine as a `carry` path).
#
# 1. Here: bash scripts/gpu_pack_data.sh
#    gpu_data/sim                           <- data/train/sim (simulator pairs, as JPEG, no eval-only flows), if it exists
#    gpu_data/real/sacre_coeur              <- ../shared/data/real/sacre_coeur
#    gpu_data/real/strecha/Herz-Jesus-P25   <- ../shared/data/real/strecha/Herz-Jesus-P25
#    (fountain-P11, entry-P10 and Herz-Jesus-P8 stay out: they are held out for benchmarking.)
# 2. The device tool, one call (leave kind out: one H100; ~7.5 min of the job plus 1-2 min of start-up, so a
#    15-min session has no room for a second full run: give_back afterwards, or rerun at once with --budget-s 180):
#      run(command="bash scripts/gpu_train_kadfp.sh", carry=["gpu_data"], timeout_s=560)
# 3. The reply's files (under its files_at, read-only): kadfp.pt, TRAINING.md, loss_log.jsonl, loss_curve.csv,
#    loss_curve.png, summary.json, gpu_job.log. Copy them out, e.g. to data/train/kadfp_gpu/, look at
#    loss_curve.png and summary.json (steps, steps_per_s, final losses), then compare with the shipped weights:
#      .venv/bin/rephoto bench align --quick --methods kadfp --out reports/bench_shipped
#      .venv/bin/rephoto bench align --quick --methods kadfp --checkpoint kadfp=data/train/kadfp_gpu/kadfp.pt \
#        --out reports/bench_gpu
#    (and the full `bench align` if the quick one wins). Both weights trained on Herz-Jesus-P25, so bench align
#    scores fountain-P11 and entry-P10 only (it skips the sites a checkpoint's train_scenes name).
# 4. If the GPU weights win: cp data/train/kadfp_gpu/{kadfp.pt,TRAINING.md} rephoto/stage2/kadfp/weights/ and add
#    the benchmark numbers to TRAINING.md (its Machine line already names the GPU; its Data line says gpu_data/...:
#    the sources are listed above).
set -euo pipefail
cd "$(dirname "$0")/.."
REAL=${REAL:-../shared/data/real}
MAX_MIB=50
rm -rf gpu_data
mkdir -p gpu_data/real/strecha
PY=${PY:-.venv/bin/python}
if [ -d data/train/sim ]; then
  # The training view only: images re-encoded as JPEG (quality 95), no evaluation-only flows (~10× smaller).
  "$PY" - data/train/sim gpu_data/sim <<'PYEOF'
import json, sys
from pathlib import Path
import cv2
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
(dst / "images").mkdir(parents=True)
manifest = json.loads((src / "simpairs.json").read_text())
for pair in manifest["pairs"]:
    pair.pop("gt_flow_eval_only", None)
    for key in ("target", "current"):
        jpg = Path(pair[key]).with_suffix(".jpg")
        cv2.imwrite(str(dst / jpg), cv2.imread(str(src / pair[key])), [cv2.IMWRITE_JPEG_QUALITY, 95])
        pair[key] = jpg.as_posix()
(dst / "simpairs.json").write_text(json.dumps(manifest))
PYEOF
else
  echo "note: no data/train/sim (make it with: .venv/bin/rephoto sim pairs --out data/train/sim" \
       "--pairs-per-viewpoint 6); packing the real photos only"
fi
cp -r "$REAL/sacre_coeur" gpu_data/real/sacre_coeur
cp -r "$REAL/strecha/Herz-Jesus-P25" gpu_data/real/strecha/Herz-Jesus-P25
du -sh gpu_data/sim gpu_data/real/sacre_coeur gpu_data/real/strecha/* 2>/dev/null || true
size=$(du -sm gpu_data | cut -f1)
echo "gpu_data: ${size} MiB (limit ${MAX_MIB}; the working tree and carried paths travel within 64 MiB)"
if [ "$size" -gt "$MAX_MIB" ]; then
  echo "gpu_data is over ${MAX_MIB} MiB: pack less (e.g. fewer simulator pairs)" >&2
  exit 1
fi
