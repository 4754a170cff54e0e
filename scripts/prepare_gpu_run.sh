#!/bin/sh
# Run here (the CPU machine, with network), from the repository root, before a GPU run: fills the
# ignored folder .gpu/ with what the device machine cannot fetch (it reaches no network): the
# Debian packages of the header-only C++ dependencies (Eigen, nanoflann), the Python 3.12 wheels
# of graphfit's dependencies that its image lacks, the training meshes and, if there is one, the
# training campaign's last state (so that the GPU run continues it; CAMPAIGN names its config,
# default campaign: configs/$CAMPAIGN.toml, runs/$CAMPAIGN). Then
#   device run, carry [".gpu"], command "sh scripts/gpu_train.sh"
# Nothing of .gpu/ is committed; it stays under the 64 MiB that a device call carries.
set -eu
cd "$(dirname "$0")/.."
MESHES=${MESHES:-../shared/data/meshes/train}
CAMPAIGN=${CAMPAIGN:-campaign}
grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
rm -rf .gpu && mkdir -p .gpu/debs .gpu/wheels .gpu/run
(cd .gpu/debs && apt-get download libeigen3-dev libnanoflann-dev)
for wheel in trimesh plyfile laspy lazrs; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .gpu/wheels "$wheel"
done
cp -r "$MESHES" .gpu/meshes
echo "$CAMPAIGN" > .gpu/run/campaign
for name in last_state.pt best.pt; do  # best.pt only once a validation beat the run's record
  if [ -f "runs/$CAMPAIGN/$name" ]; then cp "runs/$CAMPAIGN/$name" .gpu/run/; fi
done
du -sh .gpu
