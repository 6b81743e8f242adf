# DeepSpeed ZeRO (Lightning's DeepSpeedStrategy); needs `pip install "vidar[deepspeed]"`.
defaults:
  - gpu
  - _self_
devices: 8               # GPUs per node
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DeepSpeedStrategy
  stage: 2               # ZeRO stage: 1 (optimizer states), 2 (+ gradients), 3 (+ parameters)
  offload_optimizer: false
  offload_parameters: false   # stage 3 only
  timeout_s: auto         # collectives' timeout (s); auto: 30 min + callbacks.aloha_eval's episodes x episode_budget_s
