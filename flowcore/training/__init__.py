"""Layer 3, training: the data cache built from the shared mocap (data), skeleton augmentation
(augment) and the training loop, single process or DDP under torchrun (train).

May import base, motion and model; never `renderer`. Data: `prompts/*.yaml` (caption templates).
"""
