# Tiny synthetic run used by tests/test_workflow_*.py (seconds per stage on one core): every stage
# runs, training stops after max_steps.
run_name: test
results_dir: results
data_dir: null
data:
  source: synthetic
  synthetic: {seed: 0, drives: 3, frames: 6, kitti2015: 3, height: 32, width: 96}
  kitti:
    raw_manifest: data_manifests/kitti_raw_archives.tsv
    kitti2015_manifest: data_manifests/kitti2015_archives.tsv
    train_scenes: data_manifests/kitti_train_scenes.txt
    val_scenes: data_manifests/kitti_val_scenes.txt
    excluded_scenes: data_manifests/kitti_excluded_scenes.txt
    base_url: null
    local_archives: null
download: {jobs: 2, retries: 1}
shard: {train_shards: 1, val_shards: 1, kitti2015_shards: 1, kitti2015_diagnostic_frames: true, image_format: png,
        seed: 0, threads: 1}
wsvd:
  enabled: false
  source: synthetic
  path: null
  clips: null
  config: configs/curation/wsvd_synthetic.yaml
  shards: 1
  seed: 0
  jobs: 1
  synthetic: {seed: 0, frames: 20, height: 64, width: 96}
train: {experiment: configs/experiments/synthetic_selfsup.yaml, gpus: 0, threads: 1, max_steps: 2}
finetune:
  stages:
    - name: synthetic
      experiment: configs/experiments/synthetic_finetune.yaml
      train_ids: train
      val_ids: val
# 3 KITTI 2015-style scenes: ids 0, 1 are "train", id 2 is "val" (the first of the 40 held-out ids).
evaluate: {selfsup_ids: all, finetune_ids: val, baselines: true, pictures: true, export: true, threads: 1}
wild:
  enabled: false
  experiment: configs/experiments/wild_synthetic.yaml
  reference_experiment: configs/experiments/wild_synthetic_assumed.yaml
  test: {source: synthetic, path: null, synthetic: {seed: 1, videos: 1}}
