# Embodied pre-training on a mixture of datasets (data.mixture), sampled in proportion to size.
pretrain:
  data: mixture      # mixture | target
  max_steps: 100     # paper: 10,000 at batch 128
  max_minutes: null  # a wall-clock budget: the stage stops at max_steps or after these minutes of training, whichever comes first
  lr: null           # null: backbone.optim.lr
  warmup_steps: null # null: backbone.optim.warmup_steps
  lr_decay: constant   # after the warm-up: constant (the paper's) | cosine (to 0 at max_steps) | cooldown (constant, then
                       # linear to 0 over the last lr_cooldown of the budget: of max_steps, or of max_minutes when they end it)
  lr_cooldown: 0.2
