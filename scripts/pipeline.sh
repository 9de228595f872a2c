#!/usr/bin/env bash
# The main job: the whole Snakemake pipeline on the built-in synthetic KITTI world.
# Extra arguments go to snakemake (e.g. a target, --forcerun RULE, --configfile configs/pipeline_kitti.yaml).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"  # rules call `python -m mmsf` from PATH
exec .venv/bin/snakemake --cores "${MMSF_CORES:-2}" --printshellcmds "$@"
