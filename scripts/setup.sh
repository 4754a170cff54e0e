#!/bin/sh
# Installs graphfit and everything it needs on a fresh Debian 12 machine with Python 3.11 (as root).
# Nothing is downloaded at build or run time beyond these packages: torch comes from the local
# wheel that `pip install torch==2.13.0` finds on this kind of machine.
set -eu
cd "$(dirname "$0")/.."
apt-get update
apt-get install -y --no-install-recommends build-essential cmake libeigen3-dev libnanoflann-dev
python -m pip install torch==2.13.0 "scikit-build-core>=0.10" numpy
# --no-build-isolation: compile against the torch just installed (same C++ ABI at run time).
python -m pip install --no-build-isolation ".[test]"
