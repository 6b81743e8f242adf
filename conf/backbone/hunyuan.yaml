# HunyuanVideo-I2V over diffusers (vidar.backbones.hunyuan): 16-channel VAE latents, LLaVA-Llama-3 + CLIP-L text,
# first latent frame token-replaced by the clean observation. Real weights: backbone.pretrained=
# hunyuanvideo-community/HunyuanVideo-I2V (fetched into the Hugging Face cache) or a local diffusers-format copy
# (transformer/, vae/, text_encoder/, text_encoder_2/, tokenizer/, tokenizer_2/); backbone.preset=tiny builds a random-init model of
# the same classes for CPU work. data.num_frames should be 4k+1 (e.g. 61), data.height /
# data.width multiples of 16; other clips are padded (repeated last frame / edges) with a warning.
name: hunyuan
preset: i2v_13b                # i2v_13b (real weights) or tiny (random init, offline tokenizers)
pretrained: null               # i2v_13b: the hub id hunyuanvideo-community/HunyuanVideo-I2V or a local copy
params:
  preset: ${backbone.preset}
  pretrained: ${backbone.pretrained}
  gradient_checkpointing: false
  max_text_tokens: null        # null: 256 for i2v_13b (diffusers' HunyuanVideo default), 128 for tiny
  dtype: float32               # frozen text encoders: float32, bfloat16 or float16 (the trained transformer keeps
                               # float32 master weights; compute in bf16 with trainer.precision=bf16-mixed)
  embedded_guidance: 6.0       # the distilled transformer's embedded guidance (diffusers' I2V example value)
optim:                         # the paper's HunyuanVideo fine-tuning values (pre-training: lr 1e-4)
  lr: 5.0e-5
  warmup_steps: 500
  weight_decay: 0.0
