# The shipped default model (issue 6): a CPU-sized FlowTransformer trained on Bandai-Namco 2 + the Mixamo
# characters, about two hours on 2 CPU cores. Build the data cache first:
#   flowreel data build --data-root ../shared/data --out data_cache/default
# then:
#   flowreel train --config configs/default.yaml            # resumable: add --resume after an interruption
# Paths are relative to the working directory. Every key is documented in flowcore/train.py (TrainConfig).
data: data_cache/default
split: train
val_split: val
sources: null                # both bandai and mixamo
window: 120                  # frames = 4 s at the cache's 30 fps; also the model's max_frames
num_workers: 0               # windows are cheap numpy slices; a worker would compete for the 2 cores

text_encoder: minilm
model: default               # flowcore.model.PRESETS["default"]: 6 layers, D_h 176, 4 heads (~8M parameters)
model_overrides:
  dropout: 0.0               # dropout's RNG costs ~1/4 of a CPU step; a 2-hour run sees each window ~15 times

batch_size: 32
steps: 1500
lr: 5.0e-4
min_lr_ratio: 0.1
weight_decay: 5.0e-3
betas: [0.9, 0.999]
warmup: 100
schedule: cosine
grad_clip: 1.0
ema_decay: 0.999
ema_warmup: true

p_both: 0.1
p_text: 0.1
lambda_gen: 1.0
lambda_ret: 1.0

seed: 0
out: runs/default
checkpoint_every: 50
log_every: 10
eval_every: 100
eval_batches: 4
threads: 2
device: auto
