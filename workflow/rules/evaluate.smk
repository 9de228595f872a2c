# Evaluate checkpoints (and the untrained / constant baselines) on KITTI 2015 shards; export the
# final model's estimates in the KITTI submission format.


rule evaluate:
    input:
        checkpoint=model_checkpoint("{model}"),
        data=kitti2015_index("{ids}"),
    output:
        metrics=results("eval", "{model}", "{ids}", "metrics.json"),
    params:
        data=dir_of("data"),
        pictures=pictures_flag,
    log:
        log_file("evaluate_{model}_{ids}.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    shell:
        "python -m mmsf evaluate --checkpoint {input.checkpoint:q} --data {params.data:q}"
        " --out {output.metrics:q} {params.pictures} > {log:q} 2>&1"


rule evaluate_baseline:
    input:
        # The untrained network uses the self-supervised experiment's model definition.
        experiment=repo_path(config["train"]["experiment"]),
        data=kitti2015_index("{ids}"),
    output:
        metrics=results("eval", "baseline_{baseline}", "{ids}", "metrics.json"),
    params:
        data=dir_of("data"),
        pictures=pictures_flag,
    log:
        log_file("evaluate_baseline_{baseline}_{ids}.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    shell:
        "python -m mmsf evaluate --baseline {wildcards.baseline} --config {input.experiment:q}"
        " --data {params.data:q} --out {output.metrics:q} {params.pictures} > {log:q} 2>&1"


rule export:
    input:
        checkpoint=model_checkpoint("{model}"),
        data=kitti2015_index("{ids}"),
    output:
        report=results("export", "{model}", "{ids}", "export_report.json"),
    params:
        data=dir_of("data"),
        out=dir_of("report"),
    log:
        log_file("export_{model}_{ids}.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    shell:
        "python -m mmsf export-kitti --checkpoint {input.checkpoint:q} --data {params.data:q}"
        " --out {params.out:q} > {log:q} 2>&1"
