# Task progress (vidar.rerank.progress): a small CNN trained on the target demonstrations to read how far
# through the task a frame is (0 first, 1 last) scores each imagined clip by the progress it reaches, minus
# any progress it loses, plus the heuristic's pixel plausibility. `train` trains the model as its progress
# stage (target=all with reranker=progress, or target=progress) into RUN/progress/weights.safetensors.
name: progress
params:
  run: null          # the run whose progress/ model scores; null: the Vidar policy's own run
  model: null        # or a weights file (a progress stage's weights.safetensors)
  weights: {progress: 1.0, regress: 1.0, plausible: 0.0}
  batch: 64          # frames through the model at once
train:               # the progress stage
  max_steps: 300
  batch_size: 32
  stride: 2          # every k-th stored frame of each demonstration
  width: 16          # the CNN's first channels (16 -> about 60 k parameters)
  lr: 2.0e-3
  warmup_steps: 20
  weight_decay: 1.0e-2
  augment:
    color_jitter: 0.2
    flip: false
