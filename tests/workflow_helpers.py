"""Run the real Snakemake of this repository on a working directory outside it (tests/test_workflow_*)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
SNAKEFILE = REPO / "Snakefile"
CONFIGS = REPO / "configs"
# The tiny synthetic run of the workflow tests (a test fixture, not a config users run).
PIPELINE_TEST = Path(__file__).resolve().parent / "configs" / "pipeline_test.yaml"
# The snakemake of the interpreter running the tests (the project venv).
SNAKEMAKE = Path(sys.executable).with_name("snakemake")


def snakemake(*args: str, workdir: Path, configfile: Path | None = None, timeout: float = 600.0,
              ) -> subprocess.CompletedProcess:
    """`snakemake --snakefile <repo>/Snakefile --directory <workdir> ...`; .snakemake/ lands in workdir.

    The venv's bin comes first on PATH so that the rules' `python -m mmsf` is the venv's python.
    """
    env = dict(os.environ, PATH=f"{SNAKEMAKE.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    command = [str(SNAKEMAKE), "--snakefile", str(SNAKEFILE), "--directory", str(workdir)]
    if configfile is not None:
        command += ["--configfile", str(configfile)]
    return subprocess.run([*command, *args], capture_output=True, text=True, env=env, timeout=timeout,
                          check=False)


def write_config(path: Path, base: str | Path, **changes) -> Path:
    """A copy of configs/<base> (or of the file ``base``) with top-level sections updated (dicts merged
    one level deep)."""
    config = yaml.safe_load((CONFIGS / base).read_text())
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(config.get(key), dict):
            config[key] = {**config[key], **value}
        else:
            config[key] = value
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def job_counts(result: subprocess.CompletedProcess) -> dict[str, int]:
    """The 'Job stats' table of a snakemake run (stderr) or dry run (stdout): rule -> number of jobs."""
    counts: dict[str, int] = {}
    lines = (result.stdout + result.stderr).splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.startswith("Job stats:"))
    except StopIteration:
        return counts
    for line in lines[start + 3:]:
        fields = line.split()
        if len(fields) != 2 or not fields[1].isdigit():
            break
        if fields[0] != "total":
            counts[fields[0]] = int(fields[1])
    return counts
