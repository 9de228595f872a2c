$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  mmsf pipeline configuration (configs/pipeline*.yaml). It says which data feed which experiments;
  hyperparameters live in the experiment YAMLs under configs/experiments/. Every object is closed
  (additionalProperties: false) so that a misspelt key is an error naming the key.
type: object
additionalProperties: false
required: [run_name, results_dir, data_dir, data, download, shard, wsvd, train, finetune, evaluate, wild]

$defs:
  path:
    type: string
    minLength: 1
  name:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
  ids:
    description: KITTI 2015 training-set ids (all = 200, train = 160, val = the 40 held-out ids)
    type: string
    enum: [all, train, val]
  threads:
    type: integer
    minimum: 1

properties:
  run_name:
    description: name of the run; every result goes to <results_dir>/<run_name>/
    $ref: "#/$defs/name"
  results_dir:
    description: folder holding all runs (relative paths are relative to the Snakemake working directory)
    $ref: "#/$defs/path"
  data_dir:
    description: >
      where archives and extracted trees live (archives/raw, archives/kitti2015, raw/, kitti2015/);
      null = <results_dir>/<run_name>/data
    type: [string, "null"]
    minLength: 1

  data:
    type: object
    additionalProperties: false
    required: [source, synthetic, kitti]
    properties:
      source:
        description: which world feeds the pipeline
        type: string
        enum: [synthetic, kitti]
      synthetic:
        description: arguments of `mmsf synth` (used when source is synthetic)
        type: object
        additionalProperties: false
        required: [seed, drives, frames, kitti2015, height, width]
        properties:
          seed: {type: integer, minimum: 0}
          drives: {type: integer, minimum: 3}
          frames: {type: integer, minimum: 5}
          kitti2015: {type: integer, minimum: 2}
          height: {type: integer, minimum: 16}
          width: {type: integer, minimum: 16}
      kitti:
        description: the real KITTI data (used when source is kitti); paths relative to the repository
        type: object
        additionalProperties: false
        required: [raw_manifest, kitti2015_manifest, train_scenes, val_scenes, excluded_scenes,
                   base_url, local_archives]
        properties:
          raw_manifest: {$ref: "#/$defs/path"}
          kitti2015_manifest: {$ref: "#/$defs/path"}
          train_scenes: {$ref: "#/$defs/path"}
          val_scenes: {$ref: "#/$defs/path"}
          excluded_scenes: {$ref: "#/$defs/path"}
          base_url:
            description: base URL for relative manifest URLs (null = the manifest's URLs as they are)
            type: [string, "null"]
            minLength: 1
          local_archives:
            description: a local folder or mirror holding the archives; replaces base_url when set
            type: [string, "null"]
            minLength: 1

  download:
    type: object
    additionalProperties: false
    required: [jobs, retries]
    properties:
      jobs: {type: integer, minimum: 1}
      retries: {type: integer, minimum: 0}

  shard:
    type: object
    additionalProperties: false
    required: [train_shards, val_shards, kitti2015_shards, image_format, seed, threads]
    properties:
      train_shards: {type: integer, minimum: 1}
      val_shards: {type: integer, minimum: 1}
      kitti2015_shards: {type: integer, minimum: 1}
      # KITTI 2015 sets also store multiview frames 12, 13: evaluate then scores the 10 -> 11 GT from the
      # middle / first time steps of clips 08..12 / 09..13 too (metrics.json "diagnostics")
      kitti2015_diagnostic_frames: {type: boolean, default: false}
      image_format: {type: string, enum: [png, jpg]}
      seed: {type: integer, minimum: 0}
      threads: {$ref: "#/$defs/threads"}

  wsvd:
    description: >
      WSVD-style stereo web videos curated into shards (`mmsf curate-wsvd`); the shards are
      R/shards/wsvd, the report R/reports/curate_wsvd.json (+ .png contact sheet)
    type: object
    additionalProperties: false
    required: [enabled, source, path, clips, config, shards, seed, jobs, synthetic]
    properties:
      enabled: {type: boolean}
      source:
        description: synthetic (rendered by `mmsf synth-wsvd`), videos (a folder of side-by-side videos)
          or frames (a root holding data/<video_id>/<frame:06d>_l.jpg and _r.jpg)
        type: string
        enum: [synthetic, videos, frames]
      path:
        description: the video folder or frame-folder root (source videos / frames)
        type: [string, "null"]
        minLength: 1
      clips:
        description: clip list, our JSON manifest or a released WSVD *_clip_frame_ids.pkl (null = whole videos)
        type: [string, "null"]
        minLength: 1
      config:
        description: curation thresholds YAML (repository-relative; null = the built-in defaults)
        type: [string, "null"]
        minLength: 1
      shards: {type: integer, minimum: 1}
      seed: {type: integer, minimum: 0}
      jobs:
        description: videos curated at once (`mmsf curate-wsvd --jobs`, the rule's threads); the output is
          byte-identical for any value
        $ref: "#/$defs/threads"
      synthetic:
        description: arguments of `mmsf synth-wsvd` (source synthetic)
        type: object
        additionalProperties: false
        required: [seed, frames, height, width]
        properties:
          seed: {type: integer, minimum: 0}
          frames: {type: integer, minimum: 17}
          height: {type: integer, minimum: 16}
          width: {type: integer, minimum: 16}
          clean:
            description: number of clean videos (default 2)
            type: integer
            minimum: 1
          calibration:
            description: fixed (f = 0.9 W, 0.54 m for every video; default) or random (each clean video its
              own focal length and baseline, unknown to curation and training)
            type: string
            enum: [fixed, random]

  train:
    type: object
    additionalProperties: false
    required: [experiment, gpus, threads, max_steps]
    properties:
      experiment: {$ref: "#/$defs/path"}
      max_steps:
        description: stop every train / finetune job after this many steps (null = the experiment's schedule)
        type: [integer, "null"]
        minimum: 1
      gpus:
        description: GPUs per train/finetune job (>1 runs torchrun); a profile's set-resources may override
        type: integer
        minimum: 0
      threads: {$ref: "#/$defs/threads"}

  finetune:
    type: object
    additionalProperties: false
    required: [stages]
    properties:
      stages:
        description: fine-tuning stages run in order, each starting from the previous checkpoint
        type: array
        items:
          type: object
          additionalProperties: false
          required: [name, experiment, train_ids, val_ids]
          properties:
            name: {type: string, pattern: "^[A-Za-z0-9]+$"}
            experiment: {$ref: "#/$defs/path"}
            train_ids: {$ref: "#/$defs/ids"}
            val_ids:
              description: KITTI 2015 ids for validation during the stage (null = none)
              anyOf: [{$ref: "#/$defs/ids"}, {type: "null"}]

  evaluate:
    type: object
    additionalProperties: false
    required: [selfsup_ids, finetune_ids, baselines, pictures, export, threads]
    properties:
      selfsup_ids: {$ref: "#/$defs/ids"}
      finetune_ids: {$ref: "#/$defs/ids"}
      baselines: {type: boolean}
      pictures: {type: boolean}
      # pictures per evaluation (the first N images), written with the metrics and shown in the report
      num_pictures: {type: integer, minimum: 1, default: 4}
      export: {type: boolean}
      threads: {$ref: "#/$defs/threads"}

  wild:
    description: >
      training in the wild (supplementary "Self-Supervised Learning in the Wild"): train on the curated
      stereo videos from the self-supervised model (models/wild, and the assumed-camera reference
      models/wild_assumed), evaluated on videos of unknown calibration with ground truth (R/eval/wild)
    type: object
    additionalProperties: false
    required: [enabled, experiment, reference_experiment, test]
    properties:
      enabled:
        description: run the stage (needs wsvd.enabled)
        type: boolean
      experiment: {$ref: "#/$defs/path"}
      reference_experiment:
        description: the same run with the assumed camera (null = no reference run)
        anyOf: [{$ref: "#/$defs/path"}, {type: "null"}]
      seeds:
        description: training runs of each model, run k with the experiment's seeds + (k - 1); the
          metrics file's "summary" holds each model's mean and range over them
        type: integer
        minimum: 1
        default: 1
      test:
        type: object
        additionalProperties: false
        required: [source, path, synthetic]
        properties:
          source:
            description: synthetic (held-out videos rendered by `mmsf synth-wsvd --calibration random
              --ground-truth`), folder (path/videos/<id>.mp4 + path/gt/<id>.npz) or none (no evaluation)
            type: string
            enum: [synthetic, folder, none]
          path:
            anyOf: [{$ref: "#/$defs/path"}, {type: "null"}]
          synthetic:
            type: object
            additionalProperties: false
            required: [seed, videos]
            properties:
              seed: {type: integer, minimum: 0}
              videos: {type: integer, minimum: 1}
