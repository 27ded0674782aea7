#!/usr/bin/env bash
# Train VectorMapNet on a CUDA machine that has torch but neither the simulator nor the data
# (this workplace's device machine: its python3 holds a CUDA torch, nothing can be fetched there,
# and the 1.2 GB training split is too big to send). It installs the simulator from carried
# wheels, generates the config's train and val splits on all cores, and trains there.
#
#   here, once:  bash scripts/gpu_train_map.sh --fetch-wheels   # cp312 wheels into .whl/ (git-ignored)
#   there:       bash scripts/gpu_train_map.sh OUT [train-map options, e.g. --init-from
#                checkpoints/default/map.pt --set map_train.epochs=20 --set map_train.num_workers=12]
#                (this workplace's device tool: name .whl in its carry, and OUT under $OUT)
#
# Environment: PYTHON (default python3), VMN_CONFIG (default configs/default.toml), VMN_DEVICE
# (default cuda), VMN_DATA (default /tmp/vmn-data), VMN_WORKERS (default: all cores).
# The scenes depend on the machine and numpy's version (BENCHMARKS.md), so the data made there
# is a training set of its own; score the model here, on this machine's test split.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
if [ "${1:-}" = "--fetch-wheels" ]; then
  platforms=(--platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
  "$python" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${platforms[@]}" -d .whl shapely==2.2.0 gymnasium==1.4.0 highway-env==1.12.1 farama-notifications pygame-ce
  exit 0
fi
out=${1:?usage: bash scripts/gpu_train_map.sh OUT [train-map options] (or --fetch-wheels)}
shift
export PYTHONPATH=$PWD
if ! "$python" -c "import highway_env, shapely" 2>/dev/null; then
  [ -d .whl ] || { echo "no simulator here and no .whl/: run 'bash scripts/gpu_train_map.sh --fetch-wheels' first" >&2; exit 2; }
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/vmn-site .whl/*.whl
  export PYTHONPATH=/tmp/vmn-site:$PWD
fi
config=${VMN_CONFIG:-configs/default.toml}
data=${VMN_DATA:-/tmp/vmn-data}
started=$(date +%s)
"$python" -m eval.cli generate --config "$config" --out "$data" --splits train val --workers "${VMN_WORKERS:-$(nproc)}"
echo "generated in $(( $(date +%s) - started )) s"
"$python" -m eval.cli train-map --config "$config" --data "$data" --out "$out" --device "${VMN_DEVICE:-cuda}" \
  --no-progress "$@"
echo "done in $(( $(date +%s) - started )) s"
