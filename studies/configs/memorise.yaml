# Memorisation study (studies/memorise.py): the synthetic recipe trained on ONE clip of the KITTI
# 2015-style scene 4 of the pipeline's synthetic world (2,766 moving-box pixels whose flow is 11.9 px
# against the background's 6.7 px at 128x416), scored on that same scene; one setting = overrides of
# the base experiment (plus `objective: supervised`: the fine-tuning loss's supervised terms alone).
#   .venv/bin/python studies/memorise.py --study studies/configs/memorise.yaml --out results/study/memorise
base: configs/experiments/synthetic_selfsup.yaml
world: {seed: 0, drives: 10, frames: 40, kitti2015: 40, height: 128, width: 416}  # configs/pipeline.yaml
scene: 4
first_frame: 7            # train on the benchmark clip 07..11
sizes: [[64, 208], [128, 416]]
steps: {64x208: 200, 128x416: 100}
eval_every: 25
settings:
  recipe: {}
  supervised: {objective: supervised}                    # control: GT flow + disparity of the last step
  supervised_epe: {objective: supervised_epe}            # the same, end-point error as the flow penalty
  supervised_lr_1e-3: {objective: supervised, optimizer: {lr: 1.0e-3}}
  supervised_no_lstm: {objective: supervised, model: {preset: three_frame_no_lstm}}
  sf_smooth_100: {loss: {sf_smooth_weight: 100.0}}
  sf_smooth_0: {loss: {sf_smooth_weight: 0.0}}
  beta_0: {loss: {smooth_beta: 0.0}}                     # smoothness not edge-aware
  input_res: {loss: {photometric_resolution: input}}     # census of every scale at the input size
  finest_only: {loss: {scale_weights: [4.0, 0.0, 0.0, 0.0]}}
  no_outer: {loss: {outer_flow_weight: 0.0}}
  fb_check: {loss: {occlusion: fb_check}}
  census_plain: {loss: {photometric: census}}            # census without the occlusion-aware neighbours
  brightness_ssim: {loss: {photometric: brightness_ssim}}
  coarse_weights: {loss: {scale_weights: [1.0, 1.0, 4.0, 8.0]}}
  lr_1e-3: {optimizer: {lr: 1.0e-3}}
  no_detach: {detach_steps: 0}
  no_lstm: {model: {preset: three_frame_no_lstm}}
  search_8: {model: {overrides: {sceneflow_init_scale: 0.1, max_displacement: 8}}}
  init_1: {model: {overrides: {sceneflow_init_scale: 1.0}}}
