# Issue 11, capacity per CPU time: the shipped recipe (configs/default.yaml) from scratch with skeleton
# augmentation, stopped by the training loop's CPU time instead of a step count, so that model sizes
# are compared at equal compute (1 process x 1 thread each; process CPU time, which other jobs on the
# shared machine do not inflate as they inflate wall time).
#   bash scripts/capacity_sweep.sh            (d = 4, 8, 16 channels per joint token; resumable)
data: cache/data_v2
split: train
val_split: val
sources: null
window: 120
num_workers: 0

text_encoder: minilm
model: default
model_overrides:
  dropout: 0.0
  d_hidden: 176              # d = 8 per joint (22 joint tokens); the sweep overrides it
  n_heads: 4

batch_size: 16
steps: 1000000               # never reached: cpu_budget_s ends the run
cpu_budget_s: 1200           # 20 CPU-minutes of training loop per size
lr: 3.0e-4
min_lr_ratio: 0.1
weight_decay: 5.0e-3
betas: [0.9, 0.999]
warmup: 100
schedule: constant
grad_clip: 1.0
ema_decay: 0.999
ema_warmup: true

p_both: 0.1
p_text: 0.1
lambda_gen: 1.0
lambda_ret: 1.0

seed: 0
skeleton_augment:
  p: 0.5
  limb: [0.8, 1.25]
  global_scale: [0.5, 1.5]
out: runs/capacity
checkpoint_every: 100
log_every: 10
eval_every: 200              # EMA validation loss (fixed noise), and once more at the budget
eval_batches: 4
threads: 1
device: auto
