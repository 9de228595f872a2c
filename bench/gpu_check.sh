#!/usr/bin/env bash
# Run gpu_check/gpu_check.py (arguments passed on, e.g. --out DIR) with a Python whose torch sees a GPU.
#
# Which Python: $PYTHON if set, else the first of `python3`, `python` on PATH whose torch reports
# torch.cuda.is_available(). That one is used as it is (mmsf from this checkout via PYTHONPATH, nothing
# installed into it). Modules mmsf needs that it lacks (on the GPU machines of this project's CI:
# webdataset and its braceexpand) are installed from wheels in ./.whl into a scratch folder
# (pip --no-index: no network needed); without them the script says which are missing and how to get
# the wheels. No Python with CUDA torch: scripts/setup.sh makes .venv (the pinned CPU stack, needs the
# network) and the script runs its CPU smoke path.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
has_cuda='import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)'
py=""
for candidate in ${PYTHON:-} python3 python; do
  if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c "$has_cuda" 2>/dev/null; then
    py=$candidate
    break
  fi
done
extra=""
if [ -n "$py" ]; then
  echo "[gpu_check.sh] using $(command -v "$py") ($("$py" -c 'import torch; print("torch", torch.__version__, "CUDA", torch.version.cuda)'))"
  missing=$("$py" - <<'EOF'
import importlib.util
names = {"numpy": "numpy", "cv2": "opencv-python-headless", "yaml": "pyyaml", "tqdm": "tqdm",
         "webdataset": "webdataset", "braceexpand": "braceexpand", "pytest": "pytest",
         "tensorboard": "tensorboard"}
print(" ".join(pkg for mod, pkg in names.items() if importlib.util.find_spec(mod) is None))
EOF
)
  if [ -n "$missing" ]; then
    if compgen -G ".whl/*.whl" >/dev/null; then
      site=${TMPDIR:-/tmp}/mmsf-gpu-check-site
      echo "[gpu_check.sh] missing: $missing; installing .whl/*.whl into $site"
      "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" .whl/*.whl
      extra=$site
    else
      echo "[gpu_check.sh] $py lacks: $missing. Put their wheels in $root/.whl (on a machine with network:" >&2
      echo "  python3 -m pip download --no-deps --only-binary=:all: -d .whl webdataset==1.0.2 braceexpand)" >&2
      exit 2
    fi
  fi
else
  echo "[gpu_check.sh] no Python on PATH has a torch that sees CUDA; using .venv (scripts/setup.sh, CPU)"
  bash scripts/setup.sh
  py=.venv/bin/python
fi
export PYTHONPATH="$root${extra:+:$extra}${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
exec "$py" gpu_check/gpu_check.py "$@"
