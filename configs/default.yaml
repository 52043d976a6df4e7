# The shipped default model (issue 6): a CPU-sized FlowTransformer trained on Bandai-Namco 2 + the shared
# Mixamo characters. This is exactly the configuration of the run that produced
# flowcore/assets/default_model (see its README.md for the step count and wall time).
#   flowreel data build --data-root ../shared/data --out cache/data_v2
#   flowreel train --config configs/default.yaml --nproc 2 --resume
# (2 processes x 1 thread, DistributedDataParallel over gloo; --resume continues an interrupted run exactly, or
# starts one if runs/default has no checkpoint yet). Measured on the shared 2-core machine: 2 x 1 thread gave
# ~4x the samples/s of 1 x 2 threads when the machine is busy; ~30 samples/s (16-window batches, 120 frames)
# when it is idle. The LR is constant after warm-up so that the run can be continued across sessions; the EMA
# weights (model.safetensors) are what ships.
# Paths are relative to the working directory. Every key is documented in flowcore/training/train.py (TrainConfig).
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
steps: 20000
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
out: runs/default
checkpoint_every: 25
log_every: 10
eval_every: 500             # EMA validation loss on the val split (fixed noise)
eval_batches: 4
threads: 1                   # per process; use --nproc 2 for the two cores
device: auto
