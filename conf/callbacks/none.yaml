# Only the checkpoint callback that resuming needs.
checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  every_n_train_steps: 50
  save_last: true
  save_top_k: 0
