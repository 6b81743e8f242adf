# @package _global_
# The whole policy from scratch on 2 CPU cores in one resumable command (issue 24): 24 clean transfer-cube
# demonstrations collected, a frame autoencoder, the ResNet IDM (on real frames and their round trip through the
# autoencoder), the progress reranker's model and the tiny DiT in the autoencoder's latent space
# (backbone=latent_dit) trained on the target only, then the Vidar policy (K = 1, open loop) evaluated on 20
# unseen seeds:
#   python -m vidar train experiment=cpu_policy hydra.run.dir=RUN        # rerun the same line to resume
# Test-time scaling on the same seeds (docs/results/policy.md), RERANKER = progress (trained by the run), heuristic,
# consensus, action, random:
#   python -m vidar eval policy=vidar policy.run=RUN policy.candidates=4 policy.mode=open_loop \
#       policy.sampler=unipc policy.steps=10 reranker=RERANKER episodes=20 stop_on_success=true
defaults:
  - override /backbone: latent_dit   # 2.1 dB more imagined PSNR than the pixel DiT at 3,000 steps (docs/results/policy.md)
  - override /reranker: progress
  - override /callbacks: sim_eval
  - override /stage: [finetune]    # no pre-training: every minute goes to the target

target: all
stage:
  finetune:
    max_steps: 6000        # 57 min on 2 Xeon cores (0.57 s a step; 0.61-1.23 s on an AMD EPYC's 2): K = 1 success 2/20 at 3,000 steps, 5/20 at 6,000, 2/20 at 9,000
    # (1,000-step IDM); with the 4,000-step IDM below, 2/20 at 3,000 and 4/20 at 6,000 (K = 4 progress 5/20), 87 min of training on the EPYC;
    # with that IDM on codec round trips too, 5/20 at 6,000 (K = 4 progress 4/20), 78 min on the EPYC; a second run 4/20 (5/20), 83 min
    # the backbone's constant rate, no EMA: with video.ema_decay=0.999 and lr_decay=cosine, K = 1 0/20 (docs/results/policy.md)

data:
  root: ${data.cache}/sim/cpu_policy/transfer_cube_clean
  generate: {kind: sim, task: transfer_cube, episodes: 24, split: clean, seed: 0, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  val_episodes: 2
  fps: 5                   # 8 frames at 5 fps: 1.4 s of future per plan
  num_frames: 8
  episode_cache_mb: 256    # whole aggregated episodes in memory (72x64: 1.1 MB each)
  mixture: []
  idm_eval: null

idm:
  train:
    max_steps: 4000        # 14-23 min on an AMD EPYC's 2 cores: with the same video model, K = 1 success 0/20 after 1,000 IDM steps, 4/20 after 4,000
    # (with the round trip below, 4/20 -> 7/20 at 8,000 steps on another video model, but 40 min: the recipe past 100; from scratch
    # with 8,000 steps and codec_round_trip.precompute=true, K = 1 8/20 and K = 4 progress 4/20, 106 min on a slower day of the EPYC)
    codec_round_trip:      # half of each batch through the run's frozen autoencoder (trained first): with the same video model, K = 1 4/20 -> 8/20
      probability: 0.5
      latent_noise: 0.0    # 0.3 (27.4 dB round trips): 7/20
  optim:
    warmup_steps: 400

reranker:
  train:
    max_steps: 300

trainer:
  val_check_interval: 500
  enable_progress_bar: false
  log_every_n_steps: 50

callbacks:
  checkpoint:
    every_n_train_steps: 250
  aloha_eval:
    episodes: 20
    policy_factory:
      policy:
        # K = 1: on 40 paired seeds K = 4 with `progress` succeeded in 10 against K = 1's 15, and even a perfect pick
        # among the four candidates in 13 (bench/rerank_oracle.py); K = 1 also evaluates about 3.5 times faster
        candidates: 1
