# Scene-level split: train / val drives, KITTI 2015-overlap drives excluded.


rule split:
    input:
        train=get_scene_list("train"),
        val=get_scene_list("val"),
        exclude=get_scene_list("excluded"),
        extracted=extract_report("raw"),
    output:
        split=results("split.json"),
    params:
        root=dir_of("extracted", levels=2),
    log:
        log_file("split.log"),
    conda:
        MMSF_ENV
    threads: 1
    group:
        "shards"
    shell:
        "python -m mmsf split --train {input.train:q} --val {input.val:q} --exclude {input.exclude:q}"
        " --root {params.root:q} --out {output.split:q} > {log:q} 2>&1"
