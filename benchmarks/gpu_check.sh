#!/usr/bin/env bash
# The one prepared check for a GPU machine without network (Python 3.12 with jax + CUDA plugin, flax, optax, orbax
# already installed). Installs what is missing from the wheels in .whl/ (benchmarks/download_wheels.sh), then runs
# the full ScanNet R50 training step (benchmarks/gpu_step.py): step time, peak device memory, and the most source
# views whose step compiles within the device's memory. Finishes within 8 minutes; the tests never need it.
#   bash benchmarks/gpu_check.sh               # prints JSON lines; also writes $OUT/gpu_check.jsonl when $OUT is set
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
"$PY" -c 'import jax; print("jax", jax.__version__, jax.devices())'
missing=$("$PY" - <<'PYEOF'
import importlib.util
wanted = {'ml_collections': 'ml-collections', 'grain': 'grain', 'tensorflow_datasets': 'tensorflow-datasets',
          'array_record': 'array-record', 'cv2': 'opencv-python-headless', 'tqdm': 'tqdm',
          'safetensors': 'safetensors', 'absl': 'absl-py'}
print(' '.join(p for m, p in wanted.items() if importlib.util.find_spec(m) is None))
PYEOF
)
if [ -n "$missing" ]; then
  if [ ! -d .whl ]; then
    echo "gpu_check: missing $missing and no .whl/ folder: run benchmarks/download_wheels.sh where there is network" >&2
    exit 2
  fi
  "$PY" -m pip install --quiet --no-index --find-links .whl $missing
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export XLA_PYTHON_CLIENT_PREALLOCATE=false   # peak_bytes_in_use then reports what the step needs
OUTFILE="${OUT:+$OUT/gpu_check.jsonl}"
timeout 450 "$PY" benchmarks/gpu_step.py --budget_s=400 ${OUTFILE:+--out=$OUTFILE}
