"""`snakemake --report report.html` on the tiny synthetic world (tests/configs/pipeline_test.yaml): the
metrics tables, the learning curve, the evaluation pictures and the WSVD contact sheet, with their
captions."""

from __future__ import annotations

import json

import pytest
from workflow_helpers import PIPELINE_TEST, snakemake, write_config

pytestmark = pytest.mark.slow

RUN = "results/test"


def test_report_collects_tables_curve_pictures_and_contact_sheet(tmp_path):
    config = write_config(tmp_path / "config.yaml", PIPELINE_TEST, wsvd={"enabled": True})
    targets = [f"{RUN}/eval/selfsup/val/metrics.json", f"{RUN}/reports/curate_wsvd.json"]
    result = snakemake("--cores", "2", *targets, workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    run = tmp_path / RUN
    metrics = json.loads((run / "eval" / "selfsup" / "val" / "metrics.json").read_text())
    table = (run / "eval" / "selfsup" / "val" / "metrics.html").read_text()
    # the HTML table holds the JSON's numbers, the diagnostics included (shards with frames 07..13)
    assert f"{metrics['occ']['Fl']['all']:.2f}" in table and "middle (2 of 3)" in table
    pictures = run / "eval" / "selfsup" / "val" / "pictures"
    assert sorted(p.name for p in pictures.glob("*.png")) == ["kitti2015-000002.png"]
    lines = (run / "models" / "selfsup" / "train_log.jsonl").read_text().splitlines()
    log = [json.loads(line) for line in lines]
    assert [r["step"] for r in log if r["event"] == "eval"] == [0, 2]
    assert (run / "models" / "selfsup" / "learning_curve.png").stat().st_size > 1000

    # the report covers the DAG of the given targets (the default: the whole pipeline)
    result = snakemake("--report", "report.html", *targets, workdir=tmp_path, configfile=config)
    assert result.returncode == 0, result.stdout + result.stderr
    text = result.stdout + result.stderr
    for name in ("metrics.html", "learning_curve.png", "kitti2015-000002.png", "curate_wsvd.png"):
        assert f"Adding {name}" in text, (name, text)
    page = (tmp_path / "report.html").read_text()
    for category in ("1. Metrics", "2. Learning curve", "3. Pictures", "4. Stereo web videos"):
        assert category in page, category
