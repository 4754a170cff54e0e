#!/bin/sh
# Runs on the device machine (CUDA GPU, its image's torch and Python 3.12, no network), from the
# repository root, with .gpu/ carried (see scripts/prepare_gpu_run.sh): builds graphfit against
# the image's torch, runs the CUDA tests, makes the training data from the carried meshes and
# trains on the GPU for GPU_TRAIN_HOURS (default 0.08: the whole call fits 9 minutes),
# continuing the carried campaign state if there is one (the campaign that prepare_gpu_run.sh
# named in .gpu/run/campaign). The checkpoints, the run's log and
# record come back in $OUT.
set -eu
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu-out}
HOURS=${GPU_TRAIN_HOURS:-0.08}
CAMPAIGN=$(cat .gpu/run/campaign)
SITE=/tmp/site
SYSROOT=/tmp/sysroot
export PYTHONUNBUFFERED=1
mkdir -p "$OUT" "$SYSROOT"
start=$(date +%s)
for deb in .gpu/debs/*.deb; do dpkg -x "$deb" "$SYSROOT"; done
python3 -m pip install -q --no-index --no-deps --no-compile --target "$SITE" .gpu/wheels/*.whl
export PYTHONPATH="$SITE"
CMAKE_PREFIX_PATH="$SYSROOT/usr" python3 -m pip install -q --no-index --no-deps \
  --no-build-isolation --target "$SITE" .
echo "built in $(( $(date +%s) - start )) s"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
cd /tmp  # import the installed package, not the source tree
# The CUDA tests must pass before any training.
if ! python3 -m pytest -q -p no:cacheprovider "$OLDPWD/tests/test_device.py" > "$OUT/test_device.log" 2>&1; then
  cat "$OUT/test_device.log"; exit 1
fi
tail -n 3 "$OUT/test_device.log"
cd "$OLDPWD"
python3 -m graphfit prepare-data .gpu/meshes data/meshes100k \
  --validation bull pinion helmet hand three_peaks joint
echo "data ready at $(( $(date +%s) - start )) s"
mkdir -p "runs/$CAMPAIGN"
resume=""
if [ -f .gpu/run/last_state.pt ]; then
  for name in last_state.pt best.pt; do  # a run has no best.pt until a validation beats its record
    if [ -f ".gpu/run/$name" ]; then cp ".gpu/run/$name" "runs/$CAMPAIGN/"; fi
  done
  resume="--resume runs/$CAMPAIGN"
fi
# precision=auto: bfloat16 on the GPU (the CPU campaign runs in float32 on its C++ kernel).
# shellcheck disable=SC2086
python3 -m graphfit train --config "configs/$CAMPAIGN.toml" $resume --set device=cuda \
  --set precision=auto --set num_threads=16 --set max_hours="$HOURS" \
  --set checkpoint_every="2 minutes" \
  --quiet 2>&1 | tee "$OUT/train.log"
for name in last_state.pt last.pt best.pt average.pt; do  # average.pt: weight_average_decay
  if [ -f "runs/$CAMPAIGN/$name" ]; then cp "runs/$CAMPAIGN/$name" "$OUT/"; fi
done
tail -n 400 "runs/$CAMPAIGN/train_log.csv" > "$OUT/train_log_tail.csv"
echo "done in $(( $(date +%s) - start )) s"
