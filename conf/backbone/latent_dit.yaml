# The tiny DiT in the latent space of a frozen frame autoencoder (vidar.backbones.latent_dit): the shape of
# wan22 / hunyuan (frozen VAE + trained transformer) at CPU scale. With pretrained: null, `train` first trains
# the autoencoder on the target's frames (its autoencoder stage, RUN/autoencoder/weights.safetensors).
name: latent_dit
pretrained: null             # the frame autoencoder's weights file; null: this run trains one (below)
params:
  pretrained: ${backbone.pretrained}
  dim: 192
  depth: 4
  heads: 6
  patch_size: [2, 2, 2]      # two frames a token, 9x8 tokens per pair on 18x16 latents of 72x64 frames: 0.52x the step time
                             # of [1, 2, 2] (one frame a token); in the minutes of 1,250 steps the decoded actions 19% closer, in
                             # those of 3,000 steps K = 1 11/40 against 6/40 (docs/results/policy.md); data.num_frames even
  text_dim: 64
  text_layers: 2
  concat_first_frame: true
  prediction: x
optim:
  lr: 5.0e-4                 # 1e-3, at batch 4 or 8, for 5,000 training clips: decoded actions no closer on held-out clips (docs/results/policy.md)
  warmup_steps: 20
  weight_decay: 0.0
autoencoder:                 # the autoencoder stage (when pretrained is null)
  width: 16                  # channels of the first level (doubling per level); 16 at batch 16: about 0.3 s a step on 2 CPU cores
  latent_channels: 8
  levels: 2                  # spatial compression 2**levels (72x64 -> 18x16)
  max_steps: 800
  batch_size: 16
  stride: 1
  lr: 1.0e-3
  warmup_steps: 50
  weight_decay: 0.0
  augment: null
