# The embedded synthetic world: KITTI-layout raw archives, scene lists and a KITTI 2015-layout set.


rule synth:
    output:
        raw_manifest=os.path.join(SYNTH, "raw_manifest.tsv"),
        kitti2015_manifest=os.path.join(SYNTH, "kitti2015_manifest.tsv"),
        train_scenes=os.path.join(SYNTH, "scenes", "train_scenes.txt"),
        val_scenes=os.path.join(SYNTH, "scenes", "val_scenes.txt"),
        excluded_scenes=os.path.join(SYNTH, "scenes", "excluded_scenes.txt"),
    params:
        out=dir_of("raw_manifest"),
        world=config["data"]["synthetic"],
    log:
        log_file("synth.log"),
    conda:
        MMSF_ENV
    threads: 1
    group:
        "fetch"
    shell:
        "python -m mmsf synth --out {params.out:q} --seed {params.world[seed]}"
        " --drives {params.world[drives]} --frames {params.world[frames]}"
        " --kitti2015 {params.world[kitti2015]} --height {params.world[height]}"
        " --width {params.world[width]} --no-progress > {log:q} 2>&1"
