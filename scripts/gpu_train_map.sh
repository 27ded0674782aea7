#!/usr/bin/env bash
# Train VectorMapNet on a CUDA machine that has torch but neither the simulator nor the data:
# one that can fetch nothing, say, and to which the 1.2 GB training split is too big to send.
# It installs the simulator from wheels fetched beforehand, generates the config's train and val
# splits on all cores, and trains there.
#
#   where pip works, once:  bash scripts/gpu_train_map.sh --fetch-wheels   # into .whl/ (git-ignored)
#   on the GPU machine:     bash scripts/gpu_train_map.sh OUT [train-map options, e.g. --init-from
#                           checkpoints/default/map.pt --set map_train.epochs=20 --set map_train.num_workers=12]
#
# Environment: PYTHON (default python3), VMN_CONFIG (default configs/default.toml), VMN_DEVICE
# (default cuda), VMN_DATA (default /tmp/vmn-data), VMN_WORKERS (default: all cores), and for
# --fetch-wheels VMN_WHEEL_PYTHON, the GPU machine's Python version (default 3.12). The wheels
# are the simulator and its own needs beyond torch, numpy, scipy, pandas, matplotlib and tqdm,
# which such a machine is assumed to have. The scenes depend on the machine and numpy's version
# (BENCHMARKS.md), so the data made there is a training set of its own; score the model on this
# repository's test split.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
simulator=(shapely gymnasium highway-env)
if [ "${1:-}" = "--fetch-wheels" ]; then
  pins=()
  for name in "${simulator[@]}"; do pins+=("$(grep -i "^$name==" scripts/constraints.txt)"); done
  "$python" -m pip download -q --no-deps --only-binary=:all: --python-version "${VMN_WHEEL_PYTHON:-3.12}" \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .whl "${pins[@]}" farama-notifications pygame-ce cloudpickle
  exit 0
fi
out=${1:?usage: bash scripts/gpu_train_map.sh OUT [train-map options] (or --fetch-wheels)}
shift
export PYTHONPATH=$PWD
check='import highway_env, shapely, scipy, tqdm, matplotlib'
if ! "$python" -c "$check" 2>/dev/null; then
  [ -d .whl ] || { echo "no simulator here and no .whl/: run 'bash scripts/gpu_train_map.sh --fetch-wheels' first" >&2; exit 2; }
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/vmn-site .whl/*.whl
  export PYTHONPATH=/tmp/vmn-site:$PWD
  "$python" -c "$check" || { echo "the wheels in .whl/ do not make the simulator importable (above)" >&2; exit 2; }
fi
config=${VMN_CONFIG:-configs/default.toml}
data=${VMN_DATA:-/tmp/vmn-data}
started=$(date +%s)
"$python" -m eval.cli generate --config "$config" --out "$data" --splits train val --workers "${VMN_WORKERS:-$(nproc)}"
echo "generated in $(( $(date +%s) - started )) s"
"$python" -m eval.cli train-map --config "$config" --data "$data" --out "$out" --device "${VMN_DEVICE:-cuda}" \
  --no-progress "$@"
echo "done in $(( $(date +%s) - started )) s"
