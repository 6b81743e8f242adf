# Masked inverse dynamics model (MIDM, vidar.idm.midm): a U-Net mask m in [0,1]^{HxW}, a ResNet on
# Round(m) * frame, loss = Huber + mask_weight * mean(m). Sweep lambda with idm.mask_weight=1e-1,...
name: midm
mask_weight: 3.0e-3  # lambda of the mask term (paper: 3e-3)
params:
  width: 16          # channels of the U-Net's first level (doubling per level, capped at 16x)
  levels: 5          # down / up levels (paper: 5); inputs are padded to a multiple of 2**levels inside
  depth: 18          # timm resnet{depth} regressor, random init (paper: 50; 18 keeps CPU runs short)
  action_dim: null   # the target embodiment's action size (14 for ALOHA)
  mask_weight: ${idm.mask_weight}
  open_bias: 1.0     # initial mask logit: most pixels start visible
  mask_stride: 1     # U-Net at 1/stride of the frame, logits upsampled (2 is ~4x cheaper at 180x160)
optim:
  lr: 5.0e-4         # paper: 5e-4, AdamW (0.9, 0.999), warm-up 6,000 of 60,000 steps, weight decay 1e-2
  warmup_steps: 20   # the paper's 10% warm-up, scaled to the CPU default max_steps
  weight_decay: 1.0e-2
train:
  max_steps: 200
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
