# python -m vidar train [overrides]: train the video model G and/or the inverse dynamics model I.
defaults:
  - hydra/vidar: command
  - backbone: tiny_dit
  - idm: resnet
  - reranker: heuristic
  - render: sim
  - data: sim
  - stage: [pretrain, finetune]
  - trainer: cpu
  - callbacks: sim_eval
  - logger: csv
  - _self_
  - experiment: quickstart  # the embedded default (conf/experiment/quickstart.yaml); another named experiment replaces
                            # it (experiment=idm_table4 reproduces one row in one command), and '~experiment'
                            # leaves the base config below alone, which e.g. backbone=wan22 builds on

target: all          # what to train: video | idm | progress (reranker=progress's model) | bc (the baseline
                     # below) | all (idm, progress when reranker=progress, then video)
seed: 0
idm_beside_video: false  # target=all on CPUs: the IDM trains in a second process beside the progress and video
                         # stages, half of the threads each (vidar.stages.beside; a short recipe run 1.15x sooner on 2 cores);
                         # the other targets train one model and ignore it

video:               # the shared rectified-flow LightningModule (vidar.video.module)
  timestep_sampler: logit_normal   # uniform | logit_normal (t = sigmoid(N(mean, std)))
  timestep_shift: 1.0              # training-time shift of t (the authors' HunyuanVideo code uses 7)
  logit_mean: 0.0
  logit_std: 1.0
  text_dropout: 0.1                # classifier-free-guidance dropout of the prompt
  guidance_scale: 2.0              # at sampling (Wan: 5)
  sample_steps: 20
  sampler: euler                   # euler | unipc (diffusers' UniPCMultistepScheduler, Wan's and the authors')
  sample_shift: 3.0                # at sampling (Wan: 5)
  val_samples: 1                   # clips imagined and written (mp4 + PNG) at each validation
  ema_decay: null                  # e.g. 0.999 keeps an EMA of the weights (Lightning's EMAWeightAveraging)
  state_conditioning: false        # true: G also sees the joint state (qpos) at the first frame, as one token beside
                                   # the prompt's (vidar.video.state); its clips must carry qpos (the target's do)
  encoding_cache: auto             # cache VAE latents + text embeddings on disk: auto (backbones with frozen
                                   # encoders: wan22, hunyuan) | true | false; keyed by backbone + data hash
  encoding_cache_dir: ${oc.env:VIDAR_CACHE,'~/.cache/vidar'}/encodings

bc:                  # target=bc: the direct visuomotor baseline (vidar.policies.bc; eval with policy=bc policy.run=RUN)
  chunk: 20          # actions predicted per observation, at the demonstrations' stored rate (20 at 10 Hz: 2 s)
  dim: 128           # transformer width, heads and encoder / decoder layers
  heads: 4
  layers: 2
  width: 32          # the conv stem's first channels (frames -> a grid of tokens at 1/8 of the frame)
  max_steps: 10000   # 24 demos on 2 CPU cores: 15 min, 12/20 unseen seeds; 2,000 steps: 0/20 (docs/results/policy.md)
  batch_size: 16
  stride: 1
  lr: 5.0e-4
  warmup_steps: 100
  weight_decay: 1.0e-2
  augment:
    color_jitter: 0.2
    flip: false

hydra:
  callbacks:
    idm_summary:     # a multirun that trains IDMs ends with idm_summary.{csv,md,png} in its sweep folder
      _target_: vidar.idm.sweep.IDMSweepSummary
  job:
    name: train
  help:
    header: |
      vidar train: train the video model (target=video), the inverse dynamics model (target=idm) or both
      (target=all, the default), stage by stage (stage=[pretrain,finetune]). Rerun with the same
      hydra.run.dir to resume from the last checkpoint of the unfinished stage.
    footer: |
      Examples:
        python -m vidar train                                   # the embedded default (experiment=quickstart), no downloads
        python -m vidar train experiment=cpu_policy             # the whole policy from scratch on 2 CPU cores, 98 min
        python -m vidar train '~experiment' backbone=wan22 backbone.pretrained=DIR   # from the base config alone
        python -m vidar train -m video.timestep_shift=1,3       # one run per value
