# mmsf pipeline configuration: the default run, on the embedded synthetic world.
# Validated against workflow/schemas/pipeline.schema.yaml (unknown keys are errors).
# It only says which data feed which experiments; hyperparameters live in configs/experiments/.
# Relative repository paths (experiments, manifests, scene lists) resolve against the repository;
# results_dir and data_dir resolve against the Snakemake working directory.

# Name of this run: everything it produces goes to <results_dir>/<run_name>/.
run_name: synthetic
# Folder holding all runs.
results_dir: results
# Where downloaded archives and extracted trees live (null = <results_dir>/<run_name>/data).
data_dir: null

data:
  # Which world feeds the pipeline: synthetic (rendered here, no download) or kitti.
  source: synthetic
  # The synthetic world (`mmsf synth`): KITTI-layout raw drives and a KITTI 2015-layout set.
  synthetic:
    # Seed of the renderer: same seed, same bytes.
    seed: 0
    # Number of raw drives (split into train / val / excluded scene lists by `mmsf synth`).
    drives: 10
    # Frames per drive.
    frames: 40
    # Number of KITTI 2015-style scenes; 40 holds 7 of the 40 KITTI validation ids (2, 34..39).
    kitti2015: 40
    # Image size in pixels.
    height: 128
    width: 416
  # The real KITTI data (used when source is kitti; see configs/pipeline_kitti.yaml).
  kitti:
    # Archive manifests (name, url, size, sha256) of the raw drives and of KITTI Scene Flow 2015.
    raw_manifest: data_manifests/kitti_raw_archives.tsv
    kitti2015_manifest: data_manifests/kitti2015_archives.tsv
    # Scene-level split of Multi-Mono-SF: 25 train, 7 val, 29 KITTI 2015-overlap drives excluded.
    train_scenes: data_manifests/kitti_train_scenes.txt
    val_scenes: data_manifests/kitti_val_scenes.txt
    excluded_scenes: data_manifests/kitti_excluded_scenes.txt
    # Base URL for relative manifest URLs (null = the manifest URLs as they are).
    base_url: null
    # A folder that already holds the archives (copies or a mirror); used instead of the internet.
    local_archives: null

download:
  # Archives downloaded at once.
  jobs: 4
  # Retries per archive on transient failures (with backoff; partial files are resumed).
  retries: 5

shard:
  # Shard count of the raw train / val clips and of each KITTI 2015 set; use at least
  # GPUs x loader workers shards so that every rank and worker gets data.
  train_shards: 8
  val_shards: 2
  kitti2015_shards: 2
  # KITTI 2015 sets also hold multiview frames 12, 13, so that evaluate reports the 10 -> 11 GT from the
  # middle and first time steps of clips 08..12 / 09..13 next to the benchmark's last step (diagnostics).
  kitti2015_diagnostic_frames: true
  # Image bytes in the shards: png (as shipped) or jpg (re-encoded, ~5x smaller, as the released code).
  image_format: png
  # Seed of the permutation that spreads samples over shards.
  seed: 0
  # CPU threads per validate / shard job (PNG checks, JPEG transcoding).
  threads: 1

wsvd:
  # Stereo web videos (WSVD-style), quality-filtered into shards R/shards/wsvd with a report
  # of every clip (R/reports/curate_wsvd.json + .png contact sheet).
  enabled: true
  # synthetic (tiny rendered videos with injected defects), videos (a folder of side-by-side videos)
  # or frames (ROOT/data/<video_id>/<frame:06d>_l.jpg + _r.jpg, the released WSVD loader's layout).
  source: synthetic
  # The video folder or frame-folder root (source videos / frames).
  path: null
  # Clip list: our JSON manifest or a released WSVD *_clip_frame_ids.pkl (null = each video is one clip).
  clips: null
  # Curation thresholds (null = the built-in defaults, meant for web videos of 360p and more).
  config: configs/curation/wsvd_synthetic.yaml
  # Number of tars, and the seed of the permutation that spreads samples over them.
  shards: 2
  seed: 0
  # Videos curated at once (worker processes, the rule's threads; Snakemake caps it at --cores);
  # the output is byte-identical for any value.
  jobs: 2
  # `mmsf synth-wsvd` (source synthetic): `clean` clean videos + one per defect; calibration random
  # gives each clean video its own focal length and baseline, which curation and training never see.
  synthetic: {seed: 0, frames: 28, height: 64, width: 96, clean: 4, calibration: random}

train:
  # Experiment of the self-supervised training (model, loss, schedule, loader).
  experiment: configs/experiments/synthetic_selfsup.yaml
  # GPUs per train / finetune job: 0 = CPU or whatever device the experiment picks, >1 = torchrun.
  gpus: 0
  # Stop every train / finetune job after this many steps (null = the experiment's full schedule);
  # a smoke test of the chain, not a way to train.
  max_steps: null
  # CPU threads per train / finetune job (torch threads).
  threads: 2

finetune:
  # Fine-tuning stages, in order; each starts from the previous one's checkpoint (the first from
  # the self-supervised model). train_ids / val_ids: which KITTI 2015 ids supervise and validate
  # the stage (all = 200, train = 160, val = the 40 held-out ids; val_ids null = no validation).
  stages:
    - name: synthetic
      experiment: configs/experiments/synthetic_finetune.yaml
      train_ids: train
      val_ids: val

evaluate:
  # KITTI 2015 ids the self-supervised model (and the baselines) are evaluated on.
  selfsup_ids: all
  # KITTI 2015 ids the last fine-tuned model is evaluated on (held out from its training).
  finetune_ids: val
  # Also evaluate the untrained network and the constant baseline, for reference.
  baselines: true
  # Write error pictures next to each metrics.json.
  pictures: true
  # Export the last fine-tuned model's estimates in the KITTI submission format.
  export: true
  # CPU threads per evaluate / export job.
  threads: 1

wild:
  # Training in the wild (supplementary "Self-Supervised Learning in the Wild"): train on the curated
  # stereo videos (R/shards/wsvd) from the self-supervised model with the normalised disparity and the
  # per-pair disparity scale fit (R/models/wild), and, as the reference, the same run with the shards'
  # assumed 0.54 m / f = 700 px camera (R/models/wild_assumed); both and the self-supervised model are
  # evaluated on videos of unknown calibration (R/eval/wild/metrics.json). Needs wsvd.enabled.
  enabled: true
  experiment: configs/experiments/wild_synthetic.yaml
  # The assumed-camera reference run (null = none).
  reference_experiment: configs/experiments/wild_synthetic_assumed.yaml
  # Training runs of each model (run k: the experiment's seeds + k - 1). Runs this short vary with the
  # seed, so metrics.json's "summary" holds each model's mean and range over its runs; compare those.
  seeds: 3
  test:
    # synthetic: held-out videos rendered with their own seed, a random camera each, and ground truth;
    # folder: `path` holds videos/<id>.mp4 (side by side) and gt/<id>.npz; none: no evaluation.
    source: synthetic
    path: null
    # Frames and view size are those of wsvd.synthetic.
    synthetic: {seed: 1, videos: 6}
