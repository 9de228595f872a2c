# Multi-Mono-SF semi-supervised fine-tuning, stage 2 (paper Sec. 4 and supplementary; released
# scripts/ft_2nd_stage.sh with the loss bug fixed): stage 1 (kitti_finetune_stage1.yaml) on all 200
# KITTI 2015 ids, without validation. Loaded strictly by `mmsf finetune --config`
# (mmsf.training.config.FinetuneConfig); the model comes from --init.
base: kitti_finetune_stage1.yaml

kitti_data:
  epoch_samples: 200      # all 200 ids

val_data: null            # no held-out ids left

run:
  val_interval: 0         # no validation in stage 2
