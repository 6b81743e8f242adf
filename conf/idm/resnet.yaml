# ResNet inverse dynamics baseline: one aggregated frame -> one 14-dim action (vidar.idm.resnet).
name: resnet
params:
  depth: 18          # timm resnet{depth}; random init (nothing is downloaded)
  action_dim: null   # the target embodiment's action size (14 for ALOHA)
  weights: null      # a local .safetensors / .pt file of timm resnet weights
optim:
  lr: 5.0e-4         # paper: 5e-4, warm-up 6,000 of 60,000 steps, weight decay 1e-2
  warmup_steps: 20
  weight_decay: 1.0e-2
train:
  max_steps: 150
  batch_size: 16
  stride: 1          # use every `stride`-th frame of each episode
  val_train_episodes: 0  # also validate this many training episodes (idm/train_accuracy: the paper's 95% criterion)
  extra_data: []     # more sources the IDM trains on next to the target ([{root, generate, ...}], mixed by size)
  augment:
    color_jitter: 0.2  # brightness / contrast / saturation strength; 0 turns it off
    flip: false        # mirror frames and swap the arms (vidar.data.augment)
  codec_round_trip:    # train on frames as a latent video model's frozen codec returns them (vidar.idm.codec_round_trip)
    probability: 0.0   # share of each training batch's frames replaced by decode(encode(frame)); 0 turns it off
    latent_noise: 0.0  # std of Gaussian noise on the normalised latents before decoding
    weights: null      # the autoencoder's weights file; null: the run's own autoencoder/weights.safetensors
    precompute: false  # true: each frame's round trip once, before training (needs latent_noise 0); false: every batch
  reimagined:          # train on the demonstrations' clips as a trained video model renders them (vidar.idm.reimagined)
    run: null          # a run folder with a trained video model (e.g. a finished experiment=cpu_policy run)
    probability: 0.0   # share of the training items that take their re-imagined frame; 0 turns it off
    strength: 0.5      # share of the sampler's steps run from the partly noised clip (1: imagined from the first frame alone)
    steps: null        # sampler settings; null: the run's video.sample_steps / sampler / guidance_scale / sample_shift
    sampler: null
    guidance_scale: null
    shift: null
    batch_size: 8      # clips per sampling call
    seed: 0
