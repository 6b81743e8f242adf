# Lightning callbacks, by name; set one to null to drop it (callbacks.lr_monitor=null).
checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  every_n_train_steps: 50
  save_last: true
  save_top_k: 0
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
