# Evaluate checkpoints (trained ones and the untrained / constant baselines, which are written as
# ordinary checkpoints) on KITTI 2015 shards; export the final model's estimates in the KITTI
# submission format.


rule evaluate:
    input:
        checkpoint=model_checkpoint("{model}"),
        data=kitti2015_index("{ids}"),
    output:
        metrics=results("eval", "{model}", "{ids}", "metrics.json"),
        table=report(results("eval", "{model}", "{ids}", "metrics.html"), caption="../report/metrics.rst",
                     category="1. Metrics", labels={"model": "{model}", "ids": "{ids}"}),
        **evaluate_picture_outputs(),
    params:
        data=dir_of("data"),
        pictures=pictures_flag,
    log:
        log_file("evaluate", "{model}", "{ids}.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    resources:
        gpu=min(config["train"]["gpus"], 1),
        mem_mb=lambda wildcards, threads, attempt: 4000 * threads * attempt,
        runtime=240,
    group:
        "evaluate"
    # fp32: the pipeline's scores must not depend on whether the CPU has native bf16 (mmsf evaluate's
    # default picks bf16 there; docs/benchmarks.md)
    shell:
        "python -m mmsf evaluate --checkpoint {input.checkpoint:q} --data {params.data:q} --precision fp32"
        " --out {output.metrics:q} --table {output.table:q} {params.pictures} > {log:q} 2>&1"


rule make_baseline:
    input:
        unpack(get_baseline_input),
    output:
        checkpoint=model_checkpoint("baseline_{baseline}"),
    params:
        # The untrained network is the self-supervised experiment's, at its evaluation resolution.
        model=lambda wildcards, input: experiment_model(input.experiment),
        kitti=optional_dir_flag("--kitti-shards", "kitti"),
    log:
        log_file("make_baseline", "{baseline}.log"),
    conda:
        MMSF_ENV
    threads: 1
    group:
        "evaluate"
    shell:
        "python -m mmsf make-baseline --kind {wildcards.baseline} --out {output.checkpoint:q}"
        " --height {params.model[height]} --width {params.model[width]} --preset {params.model[preset]}"
        " {params.kitti} > {log:q} 2>&1"


rule export:
    input:
        checkpoint=model_checkpoint("{model}"),
        data=kitti2015_index("{ids}"),
    output:
        # export.json (provenance) is written last, beside disp_0/, disp_1/, flow/.
        report=results("export", "{model}", "{ids}", "export.json"),
    params:
        data=dir_of("data"),
        out=dir_of("report"),
    log:
        log_file("export", "{model}", "{ids}.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    resources:
        gpu=min(config["train"]["gpus"], 1),
        mem_mb=lambda wildcards, threads, attempt: 4000 * threads * attempt,
        runtime=240,
    group:
        "evaluate"
    shell:
        "python -m mmsf export-kitti --checkpoint {input.checkpoint:q} --data {params.data:q}"
        " --precision fp32 --out {params.out:q} > {log:q} 2>&1"
