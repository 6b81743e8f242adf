# @package _global_
# The IDM in the paper's regime (issue 13): trained until its accuracy on the training episodes reaches
# the paper's 95% (or 30,000 steps), on 60 clean transfer-cube demonstrations, scored on held-out clean,
# unseen_background and randomized episodes. One command per row of Table 4 / the lambda table:
#   python -m vidar train experiment=idm_table4 idm=resnet hydra.run.dir=RUN       # 72x64 aggregated frames
#   python -m vidar train experiment=idm_table4 idm=midm idm.mask_weight=3e-3 hydra.run.dir=RUN
#   python -m vidar train experiment=idm_table4 idm=resnet data.height=180 data.width=160 hydra.run.dir=RUN
# Rerunning with the same hydra.run.dir resumes from the last checkpoint (every 500 steps).
defaults:
  - override /callbacks: default

target: idm

data:
  root: ${data.cache}/sim/table4/transfer_cube_clean
  generate: {kind: sim, task: transfer_cube, episodes: 60, split: clean, seed: 0, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  val_episodes: 4
  episode_cache_mb: 256   # keep whole aggregated episodes (72x64: 1.1 MB each): one HDF5 read per episode, not per frame
  idm_eval:
    clean:
      root: ${data.cache}/sim/table4/heldout_clean
      generate: {kind: sim, task: transfer_cube, episodes: 8, split: clean, seed: 500, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
    unseen_background:
      root: ${data.cache}/sim/table4/heldout_unseen_background
      generate: {kind: sim, task: transfer_cube, episodes: 8, split: unseen_background, seed: 600, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
    randomized:
      root: ${data.cache}/sim/table4/heldout_randomized
      generate: {kind: sim, task: transfer_cube, episodes: 8, split: randomized, seed: 2000, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}

idm:
  optim:
    lr: 5.0e-4
    warmup_steps: 3000     # the paper's 10%
    weight_decay: 1.0e-2
  train:
    max_steps: 30000
    batch_size: 16
    val_train_episodes: 8  # idm/train_accuracy on 8 training episodes (640 frames), unaugmented

trainer:
  val_check_interval: 1000
  limit_val_batches: 1.0   # every frame of every split (the CPU preset scores one batch)
  enable_progress_bar: false
  log_every_n_steps: 50

callbacks:
  checkpoint:
    every_n_train_steps: 500
  reached_95_percent:      # the paper's criterion: stop once the training episodes are 95% accurate
    _target_: lightning.pytorch.callbacks.EarlyStopping
    monitor: idm/train_accuracy
    mode: max
    stopping_threshold: 0.95
    patience: 1000000      # never stop for lack of progress: only the threshold (or max_steps) ends the run
    check_on_train_epoch_end: false
