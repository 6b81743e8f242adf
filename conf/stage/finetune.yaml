# Fine-tuning on the target demonstrations (data.root), from the previous stage's weights.
finetune:
  data: target
  max_steps: 200     # paper: 12,000 (Wan2.2) / 2,000 (HunyuanVideo)
  max_minutes: null  # a wall-clock budget: the stage stops at max_steps or after these minutes of training, whichever comes first
  lr: null
  warmup_steps: null
  lr_decay: constant   # after the warm-up: constant (the paper's) | cosine (to 0 at max_steps) | cooldown (constant, then
                       # linear to 0 over the last lr_cooldown of the budget: of max_steps, or of max_minutes when they end it)
  lr_cooldown: 0.2
