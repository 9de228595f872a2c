# WSVD-style stereo web videos -> quality-filtered shards + a report of every clip
# (paths and input functions: wsvd_common.smk).


rule synth_wsvd:
    output:
        expected=os.path.join(WSVD_SYNTH, "expected.json"),
    params:
        out=dir_of("expected"),
        world=WSVD["synthetic"],
    log:
        log_file("synth_wsvd.log"),
    conda:
        MMSF_ENV
    threads: 1
    shell:
        "python -m mmsf synth-wsvd --out {params.out:q} --seed {params.world[seed]}"
        " --frames {params.world[frames]} --height {params.world[height]} --width {params.world[width]}"
        " --clean {params.world[clean]} --calibration {params.world[calibration]}"
        " --layout videos --no-progress > {log:q} 2>&1"


rule curate_wsvd:
    input:
        unpack(get_wsvd_input),
    output:
        index=shard_index("wsvd"),
        report=results("reports", "curate_wsvd.json"),
        # the contact sheet mmsf curate-wsvd writes beside the report
        sheet=report(results("reports", "curate_wsvd.png"), caption="../report/wsvd_sheet.rst",
                     category="4. Stereo web videos"),
    params:
        source=wsvd_source_flag,
        options=wsvd_option_flags,
        out=dir_of("index"),
        shards=WSVD["shards"],
        seed=WSVD["seed"],
    log:
        log_file("curate_wsvd.log"),
    conda:
        MMSF_ENV
    # one worker process per video at once (Snakemake lowers it to --cores); output independent of it
    threads: WSVD["jobs"]
    shell:
        "python -m mmsf curate-wsvd {params.source} {params.options} --out {params.out:q}"
        " --report {output.report:q} --shards {params.shards} --seed {params.seed} --jobs {threads}"
        " --no-progress"
        " > {log:q} 2>&1"
