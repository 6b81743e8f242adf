# Data parallel over trainer.devices GPUs on each of trainer.num_nodes machines (Lightning's DDPStrategy).
# One machine: python -m vidar train trainer=ddp trainer.devices=4; several: hydra/launcher=slurm (conf/hydra/launcher).
defaults:
  - gpu
  - _self_
devices: 8               # GPUs per node (a number: the SLURM launcher starts one task per device)
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: null    # null: nccl on GPUs, gloo on CPUs
  find_unused_parameters: false
  gradient_as_bucket_view: true
  timeout_s: auto         # collectives' timeout (s); auto: 30 min + callbacks.aloha_eval's episodes x episode_budget_s
