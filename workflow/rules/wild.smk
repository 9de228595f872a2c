# Training in the wild (supplementary "Self-Supervised Learning in the Wild"): train on the curated
# stereo videos (R/shards/wsvd) from the self-supervised model, with the normalised disparity and the
# per-pair disparity scale fit (experiment wild.experiment, model "wild"), next to the same run with the
# shards' assumed 0.54 m / f = 700 px camera (wild.reference_experiment, model "wild_assumed"); evaluate
# both and the self-supervised model ("before") on stereo videos of unknown calibration with ground
# truth (R/eval/wild/metrics.json: scale-invariant depth and Fl).
# (paths and input functions: wild_common.smk)

wildcard_constraints:
    wild_model="|".join(WILD_RUNS),


rule synth_wsvd_test:
    output:
        expected=os.path.join(WILD_TEST, "expected.json"),
    params:
        out=dir_of("expected"),
        world=WSVD["synthetic"],
        test=WILD["test"]["synthetic"],
    log:
        log_file("synth_wsvd_test.log"),
    conda:
        MMSF_ENV
    threads: 1
    shell:
        "python -m mmsf synth-wsvd --out {params.out:q} --seed {params.test[seed]} --defects clean"
        " --clean {params.test[videos]} --calibration random --ground-truth"
        " --frames {params.world[frames]} --height {params.world[height]} --width {params.world[width]}"
        " --layout videos --no-progress > {log:q} 2>&1"


rule train_wild:
    input:
        experiment=lambda wildcards: repo_path(WILD_RUNS[wildcards.wild_model][1]),
        experiment_bases=lambda wildcards: experiment_bases(WILD_RUNS[wildcards.wild_model][1]),
        init=model_checkpoint("selfsup"),
        shards=shard_index("wsvd"),
    output:
        checkpoint=model_checkpoint("{wild_model}"),
    params:
        launch=launcher,
        max_steps=max_steps_flag,
        out=dir_of("checkpoint"),
        shards=dir_of("shards"),
        seed_offset=lambda wildcards: WILD_RUNS[wildcards.wild_model][2],
    log:
        log_file("train_{wild_model}.log"),
    conda:
        MMSF_ENV
    threads: config["train"]["threads"]
    resources:
        gpu=config["train"]["gpus"],
    shell:
        "{params.launch} train --config {input.experiment:q} --init {input.init:q} --out {params.out:q}"
        " --threads {threads} --train-shards {params.shards:q} --seed-offset {params.seed_offset}"
        " --resume --on-config-change restart {params.max_steps} > {log:q} 2>&1"


rule evaluate_wild:
    input:
        unpack(get_wild_eval_input),
    output:
        metrics=results("eval", "wild", "metrics.json"),
    params:
        checkpoints=wild_checkpoint_flags,
        dirs=wild_test_dirs,
        # every model at the in-the-wild recipe's input resolution
        model=lambda wildcards, input: experiment_model(input.experiment),
    log:
        log_file("evaluate", "wild.log"),
    conda:
        MMSF_ENV
    threads: config["evaluate"]["threads"]
    shell:
        "python -m mmsf evaluate-wild {params.checkpoints} --videos {params.dirs[0]:q} --gt {params.dirs[1]:q}"
        " --height {params.model[height]} --width {params.model[width]} --threads {threads}"
        " --out {output.metrics:q} > {log:q} 2>&1"
