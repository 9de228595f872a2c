# WebDataset shards: 5-frame raw clips per subset, and KITTI 2015 frames 07..11 with all GT maps.


rule shard:
    input:
        split=results("split.json"),
        # Shards are written only from drives the validation report passed.
        validated=results("reports", "validate_raw.json"),
        extracted=extract_report("raw"),
    output:
        index=shard_index("{subset}"),
    params:
        root=dir_of("extracted", levels=2),
        out=dir_of("index"),
        # "all" (val + train, for fine-tuning) is sized like the train set.
        shards=lambda wildcards: config["shard"][f"{wildcards.subset.replace('all', 'train')}_shards"],
        image_format=config["shard"]["image_format"],
        seed=config["shard"]["seed"],
    log:
        log_file("shard", "{subset}.log"),
    conda:
        MMSF_ENV
    threads: config["shard"]["threads"]
    resources:
        mem_mb=lambda wildcards, threads, attempt: 4000 * threads * attempt,
        runtime=720,
    group:
        "shards"
    shell:
        "python -m mmsf shard --split {input.split:q} --subset {wildcards.subset} --root {params.root:q}"
        " --out {params.out:q} --shards {params.shards} --image-format {params.image_format}"
        " --seed {params.seed} --workers {threads} --no-progress > {log:q} 2>&1"


rule shard_kitti2015:
    input:
        extracted=expand(extract_report("kitti2015/{archive}"), archive=KITTI2015_ARCHIVES),
    output:
        index=kitti2015_index("{ids}"),
    params:
        root=dir_of("extracted", levels=3),  # ROOT/<archive>/.extracted/extract_report.json
        out=dir_of("index"),
        scenes=kitti2015_scenes(),
        shards=config["shard"]["kitti2015_shards"],
        seed=config["shard"]["seed"],
        diagnostic="--diagnostic-frames" if config["shard"].get("kitti2015_diagnostic_frames") else "",
    log:
        log_file("shard_kitti2015", "{ids}.log"),
    conda:
        MMSF_ENV
    threads: 1
    resources:
        runtime=240,
    group:
        "shards"
    shell:
        "python -m mmsf shard-kitti2015 --root {params.root:q} --ids {wildcards.ids}"
        " --num-scenes {params.scenes} --out {params.out:q} --shards {params.shards}"
        " --seed {params.seed} {params.diagnostic} --no-progress > {log:q} 2>&1"
