# Self-supervised training and the semi-supervised fine-tuning stages.
#
# Both commands always get --resume: a retried or rerun job continues from its latest checkpoint
# (DIR/checkpoints/, deliberately not an output, so Snakemake never deletes it) instead of restarting.
# So --forcerun train continues the same run. --on-config-change restart: when the experiment YAML was
# edited (Snakemake reruns the stage), the run made under the old config is moved to
# DIR/stale/<UTC time>-step<N>/ and training starts again at step 0; to restart an unchanged config
# from scratch, delete DIR first.
#
# What a job requests and how many ranks it runs: TRAIN_RESOURCES, rank_threads (train_common.smk).


rule train:
    input:
        unpack(learning_curve_input),
        experiment=repo_path(config["train"]["experiment"]),
        experiment_bases=experiment_bases(config["train"]["experiment"]),
        train=shard_index("train"),
        val=shard_index("val"),
    output:
        checkpoint=model_checkpoint("selfsup"),
        **learning_curve_outputs(),
    params:
        launch=launcher,
        rank_threads=rank_threads,
        max_steps=max_steps_flag,
        out=dir_of("checkpoint"),
        train=dir_of("train"),
        val=dir_of("val"),
        eval=optional_dir_flag("--eval-shards", "eval"),
    log:
        log_file("train.log"),
    conda:
        MMSF_ENV
    threads: config["train"]["threads"]
    resources:
        **TRAIN_RESOURCES,
    shell:
        "{params.launch} train --config {input.experiment:q} --out {params.out:q} --threads {params.rank_threads}"
        " --train-shards {params.train:q} --val-shards {params.val:q} {params.eval}"
        " --resume --on-config-change restart {params.max_steps} > {log:q} 2>&1"


rule finetune:
    input:
        unpack(get_finetune_input),
    output:
        checkpoint=model_checkpoint("finetune_{stage}"),
    params:
        launch=launcher,
        rank_threads=rank_threads,
        max_steps=max_steps_flag,
        out=dir_of("checkpoint"),
        kitti=dir_of("kitti"),
        raw=dir_of("raw"),
        val=optional_dir_flag("--val-shards", "val"),
    log:
        log_file("finetune", "{stage}.log"),
    conda:
        MMSF_ENV
    threads: config["train"]["threads"]
    resources:
        **TRAIN_RESOURCES,
    shell:
        "{params.launch} finetune --config {input.experiment:q} --init {input.init:q} --out {params.out:q}"
        " --threads {params.rank_threads} --kitti-shards {params.kitti:q} --raw-shards {params.raw:q} {params.val}"
        " --resume --on-config-change restart {params.max_steps} > {log:q} 2>&1"
