#!/usr/bin/env bash
# Create .venv/ and install vmnbench into it, from this repository's own files.
#   bash scripts/setup.sh         # the suite
#   bash scripts/setup.sh test    # the suite plus test tools and the av2 / nuScenes devkits
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
pip=(.venv/bin/python -m pip install --quiet --disable-pip-version-check -c scripts/constraints.txt)
# The CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build.
"${pip[@]}" "torch==2.13.0"
if [ "${1:-}" = "test" ]; then
  "${pip[@]}" -e ".[test]"
  # Their metric code is all the tests use; their pinned numpy/shapely would downgrade ours.
  "${pip[@]}" --no-deps "av2==0.3.6" "nuscenes-devkit==1.2.0"
else
  "${pip[@]}" -e .
fi
