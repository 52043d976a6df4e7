# Issue 11, ablation at equal steps: the shipped model (cm-v1 weights, v2 normalisation) fine-tuned on the
# scaled-v2 cache for 3,000 steps WITHOUT skeleton augmentation (the control of configs/finetune_v2_aug.yaml).
#   nice -n 10 flowreel train --config configs/finetune_v2.yaml --resume
# (1 process x 1 thread, so that the two ablation runs share the two cores; --resume continues it.)
data: cache/data_v2
split: train
val_split: val
sources: null                # both bandai and mixamo
window: 120                  # frames = 4 s at the cache's 30 fps; also the model's max_frames
num_workers: 0               # windows are cheap numpy slices; a worker would compete for the 2 cores

text_encoder: minilm
model: default               # flowcore.model.transformer.PRESETS["default"] with the overrides below
model_overrides:
  dropout: 0.0               # the paper's 0.1 costs ~1/4 of a CPU step (mask RNG)
  d_hidden: 176              # 4 layers, D_h 176 (d = 8 per joint), 4 frame heads: 3.75M parameters
  n_heads: 4

batch_size: 16
steps: 3000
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
init_from: runs/base_9004   # the step-9,004 weights shipped before this fine-tune (scripts/ablation_v2.sh base)
out: runs/ft_v2
checkpoint_every: 250
log_every: 10
eval_every: 500             # EMA validation loss on the val split (fixed noise)
eval_batches: 4
threads: 1                   # per process; use --nproc 2 for the two cores
device: auto
