#!/usr/bin/env bash
# Create or update the project's virtual environment (.venv) with the pinned CPU set CI uses.
# Idempotent: re-running is a no-op unless requirements-ci.txt or pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "mmsf needs Python >= 3.11 (found $("$PY" --version 2>&1)); set PYTHON=/path/to/python3.11" >&2
  exit 1
fi
stamp=.venv/.mmsf-setup-stamp
want=$(cat requirements-ci.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c 'import mmsf, torch' 2>/dev/null; then
  exit 0
fi
echo "[setup] creating/updating .venv (pinned CPU stack: torch==2.13.0) ..."
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip >/dev/null
.venv/bin/python -m pip install --quiet -r requirements-ci.txt
.venv/bin/python -m pip install --quiet --no-deps -e .
echo "$want" > "$stamp"
echo "[setup] done: $(.venv/bin/python -c 'import torch, cv2; print("torch", torch.__version__, "opencv", cv2.__version__)')"
