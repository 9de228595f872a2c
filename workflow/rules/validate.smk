# Extract the verified archives into KITTI trees, then validate every drive the split needs.


rule extract:
    input:
        manifest=get_manifest,
        downloaded=data_path("archives", "{kind}", "download_report.json"),
    output:
        report=data_path("{kind}", "extract_report.json"),
    params:
        archives=dir_of("downloaded"),
        root=dir_of("report"),
    log:
        log_file("extract_{kind}.log"),
    conda:
        MMSF_ENV
    threads: 1
    shell:
        "python -m mmsf extract --archives {params.archives:q} --out {params.root:q}"
        " --manifest {input.manifest:q} > {log:q} 2>&1"


rule validate:
    input:
        split=results("split.json"),
        extracted=data_path("raw", "extract_report.json"),
    output:
        report=results("reports", "validate_raw.json"),
    params:
        root=dir_of("extracted"),
    log:
        log_file("validate_raw.log"),
    conda:
        MMSF_ENV
    threads: 1
    shell:
        "python -m mmsf validate --root {params.root:q} --split {input.split:q}"
        " --report {output.report:q} > {log:q} 2>&1"
