# Download the archives a manifest lists (raw drives + calib, or the KITTI 2015 set) and verify them.


rule download:
    input:
        manifest=get_manifest,
    output:
        report=data_path("archives", "{kind}", "download_report.json"),
    params:
        out=dir_of("report"),
        base_url=get_base_url,
        jobs=config["download"]["jobs"],
        retries=config["download"]["retries"],
    log:
        log_file("download_{kind}.log"),
    conda:
        MMSF_ENV
    # Retries live in the command (per archive, with backoff and HTTP Range resume): a rerun job
    # skips archives already verified, so Snakemake-level retries would add nothing.
    threads: 1
    shell:
        "python -m mmsf download --manifest {input.manifest:q} --out {params.out:q} {params.base_url}"
        " --jobs {params.jobs} --retries {params.retries} --no-progress > {log:q} 2>&1"
