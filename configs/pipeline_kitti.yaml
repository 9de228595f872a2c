# mmsf pipeline on the real KITTI data (Multi-Mono-SF recipe: self-supervised on KITTI raw,
# fine-tuned on KITTI 2015 160/40, then on all 200). Validated against
# workflow/schemas/pipeline.schema.yaml. Only the data directory is yours to choose:
#
#   snakemake --configfile configs/pipeline_kitti.yaml --config data_dir=/big/disk/kitti --cores 16
#
# The archive list holds the 61 drives of the split (~175 GB of zips, the 29 excluded ones included).
# Archives you already have: put them in one folder and set data.kitti.local_archives to it.

# Name of this run: everything it produces goes to <results_dir>/<run_name>/.
run_name: kitti
# Folder holding all runs.
results_dir: results
# Where downloaded archives and extracted trees live (~400 GB: zips + trees).
data_dir: data/kitti

data:
  # Which world feeds the pipeline.
  source: kitti
  # Unused with source kitti (the schema wants every section).
  synthetic:
    seed: 0
    drives: 8
    frames: 40
    kitti2015: 40
    height: 128
    width: 416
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
    # A folder that already holds the archives; used instead of the internet (null = download).
    local_archives: null

download:
  # Archives downloaded at once.
  jobs: 4
  # Retries per archive on transient failures (with backoff; partial files are resumed).
  retries: 5

shard:
  # Shard counts: at least GPUs x loader workers (the released code used 16 workers).
  train_shards: 256
  val_shards: 32
  kitti2015_shards: 16
  # png keeps the shipped bytes; jpg (~5x smaller) follows the released code's PNG->JPG conversion.
  image_format: png
  # Seed of the permutation that spreads samples over shards.
  seed: 0
  # CPU threads per validate / shard job (PNG checks, JPEG transcoding).
  threads: 4

wsvd:
  # Stereo web videos (WSVD-style) curated into R/shards/wsvd (+ R/reports/curate_wsvd.json).
  # Download the WSVD videos yourself (YouTube ids of the WSVD release), then set enabled: true and path.
  enabled: false
  # videos (a folder of side-by-side <video_id>.mp4) or frames (ROOT/data/<id>/<frame:06d>_l.jpg + _r.jpg).
  source: videos
  path: null
  # Clip list: the released wsvd_train_clip_frame_ids.pkl, or our JSON manifest (null = whole videos).
  clips: null
  # Curation thresholds (null = the built-in defaults of mmsf.data.wsvd.filters.CurationConfig).
  config: null
  shards: 64
  seed: 0
  # Videos curated at once (worker processes, the rule's threads; Snakemake caps it at --cores);
  # the output is byte-identical for any value.
  jobs: 2
  # Unused unless source is synthetic (the schema wants the section).
  synthetic: {seed: 0, frames: 28, height: 64, width: 96}

train:
  # Self-supervised training on the 25 train drives, validated on the 7 val drives.
  experiment: configs/experiments/kitti_selfsup.yaml
  # GPUs per train / finetune job (>1 = torchrun --standalone inside the job).
  gpus: 1
  # Stop every train / finetune job after this many steps (null = the experiment's full schedule);
  # a smoke test of the chain, not a way to train.
  max_steps: null
  # CPU threads per train / finetune job (torch threads).
  threads: 16

finetune:
  # The released recipe: stage 1 on the 160 ids validated on the 40, stage 2 on all 200.
  stages:
    - name: stage1
      experiment: configs/experiments/kitti_finetune_stage1.yaml
      train_ids: train
      val_ids: val
    - name: stage2
      experiment: configs/experiments/kitti_finetune_stage2.yaml
      train_ids: all
      val_ids: val

evaluate:
  # The self-supervised model is evaluated on all 200 training scenes (the paper's tables).
  selfsup_ids: all
  # The last stage trained on all 200, so only the benchmark server judges it fairly; val is a check.
  finetune_ids: val
  # Also evaluate the untrained network and the constant baseline, for reference.
  baselines: true
  # Write error pictures next to each metrics.json.
  pictures: true
  # Export the last fine-tuned model's estimates in the KITTI submission format.
  export: true
  # CPU threads per evaluate / export job.
  threads: 4

wild:
  # Training in the wild on your curated WSVD videos (needs wsvd.enabled): 300k steps from the KITTI
  # self-supervised model (configs/experiments/wild_kitti.yaml, the supplementary's recipe).
  enabled: false
  experiment: configs/experiments/wild_kitti.yaml
  # The assumed-camera reference run (null = none).
  reference_experiment: null
  # Training runs of each model (run k: the experiment's seeds + k - 1); with several, metrics.json's
  # "summary" holds each model's mean and range over its runs.
  seeds: 1
  # Real web videos have no ground truth: none, or a folder with videos/<id>.mp4 and gt/<id>.npz.
  test: {source: none, path: null, synthetic: {seed: 1, videos: 2}}
