# Extract the verified archives into KITTI trees, then validate every drive the split needs.


rule extract:
    input:
        manifest=get_manifest,
        downloaded=data_path("archives", "{archive_set}", "download_report.json"),
    output:
        report=extract_report("{archive_set}"),
    params:
        archives=dir_of("downloaded"),
        root=dir_of("report", levels=2),
        manifest=extract_manifest_flag,
    log:
        log_file("extract", "{archive_set}.log"),
    conda:
        MMSF_ENV
    threads: 1
    resources:
        runtime=720,
    group:
        "fetch"
    shell:
        "python -m mmsf extract --archives {params.archives:q} --out {params.root:q} {params.manifest}"
        " --no-progress > {log:q} 2>&1"


rule validate:
    input:
        split=results("split.json"),
        extracted=extract_report("raw"),
    output:
        report=results("reports", "validate_raw.json"),
    params:
        root=dir_of("extracted", levels=2),
    log:
        log_file("validate.log"),
    conda:
        MMSF_ENV
    threads: config["shard"]["threads"]
    resources:
        runtime=240,
    group:
        "shards"
    shell:
        "python -m mmsf validate --root {params.root:q} --split {input.split:q}"
        " --report {output.report:q} --jobs {threads} --no-progress > {log:q} 2>&1"
