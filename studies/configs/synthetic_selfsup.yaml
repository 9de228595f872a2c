# The synthetic recipe's study (docs/results.md): each setting with the seed pairs (run.seed, loader
# seed) (1, 2) and (2, 3); 600 steps; learning curve every 150 steps on the 7 held-out ids, final
# evaluation on all 40 KITTI 2015-style scenes:
#   .venv/bin/python studies/selfsup_study.py --study studies/configs/synthetic_selfsup.yaml \
#       --shards results/synthetic/shards --out results/study/synthetic_selfsup \
#       --zero-motion results/synthetic/eval/baseline_constant/all/metrics.json --parallel 2
base: ../../configs/experiments/synthetic_selfsup.yaml
seeds: [[1, 2], [2, 3]]
settings:
  recipe: {}                                      # detach for the whole run
  paper_detach: {detach_steps: 150}               # the paper's window ("the first 2 epochs")
  released_loss: {loss: {outer_flow_weight: 0.0}} # without the outer-flow term
  outer_x4: {loss: {outer_flow_weight: 4.0}}      # the outer-flow term 4x stronger
  lr_high: {optimizer: {lr: 4.0e-4}}              # twice the paper's learning rate
  lr_low: {optimizer: {lr: 1.0e-4}}               # half of it
  # the paper's resolution for the same CPU time: 4x the pixels, a quarter of the steps (150)
  input_128x416:
    train_data: {height: 128, width: 416}
    val_data: {height: 128, width: 416}
    schedule: {total_steps: 150, milestones: [56, 94, 112, 131]}
    detach_steps: 150
    run: {ckpt_interval: 50, val_interval: 50, image_every: 50, eval_every: 50}
