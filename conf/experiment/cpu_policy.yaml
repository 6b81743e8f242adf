# @package _global_
# The whole policy from scratch on 2 CPU cores in one resumable command (issue 24): 24 clean transfer-cube
# demonstrations collected, a frame autoencoder, the progress reranker's model and the tiny DiT in the
# autoencoder's latent space (backbone=latent_dit, two frames a token) trained on the target only, for 90 minutes,
# while the ResNet IDM (on real frames and their round trip through the autoencoder) trains beside them in a
# second process; then the Vidar policy (K = 1, open loop) evaluated on 20 unseen seeds:
#   python -m vidar train experiment=cpu_policy hydra.run.dir=RUN        # rerun the same line to resume
# The embedded default (conf/experiment/quickstart.yaml, `python -m vidar train`) is this recipe at a fifth of its video minutes.
# (98 min on 2 AMD EPYC cores, 1.55 GB, K = 1 51/80 on 80 seeds with the cool-down below, K = 4 `consensus` 33/40;
# two runs at a constant rate: K = 1 30/80 and 46/80, K = 4 `consensus` 42/80 and 50/80; docs/results/policy.md.)
# Test-time scaling on the same seeds, RERANKER = consensus (the best measured), progress (trained by the run), action,
# heuristic, random:
#   python -m vidar eval policy=vidar policy.run=RUN policy.candidates=4 policy.mode=open_loop \
#       policy.sampler=unipc policy.steps=10 reranker=RERANKER episodes=20 stop_on_success=true
defaults:
  - override /backbone: latent_dit   # 2.1 dB more imagined PSNR than the pixel DiT at 3,000 steps (docs/results/policy.md)
  - override /reranker: progress
  - override /callbacks: sim_eval
  - override /stage: [finetune]    # no pre-training: every minute goes to the target

target: all
idm_beside_video: true     # the IDM in a second process beside the video stage: the 8,000 IDM steps below fit the 100 minutes
                           # (in order, with patches of one frame and 6,000 video steps: 106 min)
stage:
  finetune:
    max_steps: 30000       # a ceiling: the stage's minutes end it (16,883 steps on 2 AMD EPYC cores: 0.46 s a step beside the IDM, 0.27 alone)
    max_minutes: 90        # with collection, autoencoder and the closing evaluation 97 min on the EPYC's 2 cores; two runs, the same
                           # but for the video model's floating-point path, K = 1 16/40 and 26/40 on 40 paired seeds (18/40 at 78 minutes)
    lr_decay: cooldown     # the rate constant, then linear to 0 over the last 18 minutes (lr_cooldown 0.2): K = 1 51/80 against the
                           # constant rate's 30/80 and 46/80; from the same step-12,000 weights at the constant rate 40/80 (+0.14, 95% CI 0.00, +0.275)
    # earlier recipes, in order, patches of one frame, 6,000 steps: K = 1 4/20 and 5/20 (4,000-step IDM, 78 and 83 min), 8/20 (8,000-step IDM, 106 min)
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
    max_steps: 8000        # 36 min beside the video stage on an AMD EPYC's 2 cores: with the same video model, K = 1 0/20 after 1,000 IDM steps,
    # 4/20 after 4,000, and on another video model with the round trip below 4/20 -> 7/20 from 4,000 to 8,000 steps
    codec_round_trip:      # half of each batch through the run's frozen autoencoder (trained first): with the same video model, K = 1 4/20 -> 8/20
      probability: 0.5
      latent_noise: 0.0    # 0.3 (27.4 dB round trips): 7/20
      precompute: true     # the training frames' round trips computed once (20 s), not every step
  optim:
    warmup_steps: 800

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
    skip_stages: [pretrain, idm]   # no replay evaluation of the IDM (14.5 min of its process, 14/20): once it ends the video
                                   # stage has both threads (0.25 s a step against 0.44); python -m vidar eval policy=replay
                                   # policy.run=RUN measures it after
    policy_factory:
      policy:
        # K = 1: on 40 paired seeds K = 4 with `progress` succeeded in 13 against K = 1's 18 (this recipe) and in 10 against
        # 15 (the in-order one, where even a perfect pick among the four candidates reached 13, bench/rerank_oracle.py);
        # K = 1 also evaluates about 3 times faster
        candidates: 1
