# Issue 25: the next default model. The shipped model (flowcore/assets/default_model) fine-tuned on
# cache/data_v3 = Bandai-Namco datasets 1 + 2 + the Mixamo characters, with the new dataset-1 contents and
# styles and several phrasings per label (flowcore/training/prompts/bandai.yaml; its `heldout:` phrasings
# never enter training). Dataset 1 is small (133 training takes vs 2,262 of dataset 2), so its windows
# are drawn 8x as often (`oversample`).
#   flowreel data build --data-root ../shared/data --out cache/data_v3
#   nice -n 2 flowreel train --config configs/finetune_v3.yaml --resume
data: cache/data_v3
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
steps: 1003                  # stopped by SIGTERM at 1003 of a planned 1,800 for the session's time (constant LR: a 1,003-step run is the same)
cpu_budget_s: 4000           # stops earlier (checkpoint + validation loss) if the steps cost more CPU
lr: 3.0e-4
min_lr_ratio: 0.1
weight_decay: 5.0e-3
betas: [0.9, 0.999]
warmup: 100
schedule: constant
grad_clip: 1.0
ema_decay: 0.999
ema_warmup: true
oversample: {bandai1: 8}   # windows per clip multiplied for the small dataset 1

p_both: 0.1
p_text: 0.1
lambda_gen: 1.0
lambda_ret: 1.0

seed: 0
init_from: flowcore/assets/default_model   # the shipped v2 fine-tune: its weights and normalisation
out: runs/ft_v3
checkpoint_every: 250
log_every: 10
eval_every: 500             # EMA validation loss on the val split (fixed noise)
eval_batches: 4
threads: 1                   # per process; use --nproc 2 for the two cores
device: auto
