#!/usr/bin/env bash
# The main job: the whole Snakemake pipeline on the built-in synthetic KITTI world.
# Extra arguments go to snakemake (e.g. a target, --forcerun RULE, --configfile configs/pipeline_kitti.yaml).
# After a successful run the Snakemake report of the same targets is written to $MMSF_REPORT
# (default report.html): metrics tables, training curves, the WSVD contact sheet and sample pictures.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"  # rules call `python -m mmsf` from PATH
.venv/bin/snakemake --cores "${MMSF_CORES:-2}" --printshellcmds "$@"
exec .venv/bin/snakemake --report "${MMSF_REPORT:-report.html}" "$@"
