# @package _global_
# The embedded default: `python -m vidar train` with no arguments composes this experiment (conf/train.yaml's
# defaults). It is experiment=cpu_policy, the recipe that trains the whole policy from scratch on 2 CPU cores,
# at a fifth of its video minutes, so that a fresh clone sees the method act within 30 minutes: 24 clean
# transfer-cube demonstrations collected, a frame autoencoder, the tiny DiT in its latent space (two frames a
# token) for 18 minutes ending in a cool-down, the ResNet IDM (3,500 steps, on real frames and their round trip
# through the autoencoder) beside it in a second process, then the Vidar policy, K = 4 futures ranked by
# `consensus`, on 10 unseen seeds.
#   python -m vidar train                        # this; rerun with the same hydra.run.dir to resume
#   python -m vidar train experiment=cpu_policy  # the 98-minute recipe (the demonstrations above are reused)
#   python -m vidar train '~experiment' ...      # the base config alone, which other backbones and experiments build on
# Measured on a fresh cache: docs/results/training.md#the-embedded-default.
defaults:
  - cpu_policy
  - override /reranker: consensus  # the best reranker measured on the recipe; needs no trained part of its own
  - _self_

stage:
  finetune:
    max_minutes: 18        # with collection, autoencoder and the closing evaluation 26 min on 2 AMD EPYC cores (2,288 steps)
idm:
  train:
    max_steps: 3500        # 16.9 of the video stage's 18 minutes on the EPYC: the video stage has both threads for the rest
  optim:
    warmup_steps: 400

callbacks:
  aloha_eval:
    episodes: 10
    policy_factory:
      policy:
        candidates: 4
