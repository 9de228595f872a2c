# Does training under bf16 autocast learn what float32 learns? The main command's self-supervised recipe
# (600 steps, 64x208) with run.amp false (fp32) and true (bf16), three seed pairs each; learning curve
# every 150 steps on the 7 held-out ids, final evaluation on all 40 KITTI 2015-style scenes (in fp32, so
# that only the training arithmetic differs). On a CPU with native bf16 (avx512_bf16 / amx_bf16):
#   .venv/bin/python studies/selfsup_study.py --study studies/configs/precision_bf16.yaml \
#       --shards results/synthetic/shards --out results/study/precision_bf16 \
#       --zero-motion results/synthetic/eval/baseline_constant/all/metrics.json --parallel 2 --threads 1
base: ../../configs/experiments/synthetic_selfsup.yaml
seeds: [[1, 2], [2, 3], [3, 4]]
settings:
  fp32: {run: {amp: false}}
  bf16: {run: {amp: true}}
