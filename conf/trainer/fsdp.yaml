# Fully sharded data parallel (Lightning's FSDPStrategy) for backbones too large to replicate (wan22 ti2v_5b).
# `no_split_modules` is filled in by vidar (vidar/training/distributed.py): the module classes the model lists
# in `_no_split_modules` (diffusers/transformers blocks, e.g. WanTransformerBlock and UMT5Block; DiTBlock for
# tiny_dit), so every transformer block is its own FSDP unit.
defaults:
  - gpu
  - _self_
devices: 8               # GPUs per node
num_nodes: 1
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD          # FULL_SHARD | SHARD_GRAD_OP | HYBRID_SHARD (shard in a node) | NO_SHARD
  auto_wrap_policy: no_split_modules     # or null: the whole model as one unit
  activation_checkpointing_policy: null  # no_split_modules: recompute each block in the backward pass
  state_dict_type: full                  # full (one file, rank 0) or sharded checkpoints
  cpu_offload: false
  process_group_backend: null
  timeout_s: auto         # collectives' timeout (s); auto: 30 min + callbacks.aloha_eval's episodes x episode_budget_s
