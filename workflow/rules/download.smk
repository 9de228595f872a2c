# Download the archives of one archive set and verify them (sizes, zip CRCs, sha256).
#
# Archive sets: "raw" (the drive zips + per-date calib zips, one job) and one set per KITTI 2015
# archive ("kitti2015/data_scene_flow", ...): those three zips all hold training/ at their top
# level, while the KITTI 2015 readers want them side by side in folders named after the archives,
# so each is downloaded (--only) and extracted on its own; the jobs also run in parallel.


rule download:
    input:
        manifest=get_manifest,
    output:
        report=data_path("archives", "{archive_set}", "download_report.json"),
    params:
        out=dir_of("report"),
        base_url=get_base_url,
        only=only_flag,
        jobs=config["download"]["jobs"],
        retries=config["download"]["retries"],
    log:
        log_file("download", "{archive_set}.log"),
    conda:
        MMSF_ENV
    # Retries live in the command (per archive, with backoff and HTTP Range resume): a rerun job
    # skips archives already verified, so Snakemake-level retries would add nothing.
    threads: 1
    resources:
        runtime=1440,
    group:
        "fetch"
    shell:
        "python -m mmsf download --manifest {input.manifest:q} --out {params.out:q} {params.base_url}"
        " {params.only} --jobs {params.jobs} --retries {params.retries} --no-progress > {log:q} 2>&1"
