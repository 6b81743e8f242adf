# Wan2.2 TI2V-5B over diffusers (vidar.backbones.wan22): 48-channel VAE latents, UMT5 text, first frame clean.
# Real weights: backbone.pretrained=Wan-AI/Wan2.2-TI2V-5B-Diffusers (fetched into the Hugging Face cache) or a
# local diffusers-format copy (transformer/, vae/, text_encoder/, tokenizer/); backbone.preset=tiny builds a
# random-init model of the same classes for CPU work. data.num_frames should be 4k+1 (e.g. 61) and sides
# multiples of 32; other clips are padded (repeated last frame / edges) with a warning.
name: wan22
preset: ti2v_5b                # ti2v_5b (real weights) or tiny (random init, offline tokenizer)
pretrained: null               # ti2v_5b: the hub id Wan-AI/Wan2.2-TI2V-5B-Diffusers or a local copy
params:
  preset: ${backbone.preset}
  pretrained: ${backbone.pretrained}
  gradient_checkpointing: false
  max_text_tokens: null        # null: 512 for ti2v_5b (diffusers' Wan2.2 default), 64 for tiny
  dtype: float32               # frozen text encoders: float32, bfloat16 or float16 (the trained transformer keeps
                               # float32 master weights; compute in bf16 with trainer.precision=bf16-mixed)
optim:                         # the paper's Wan2.2 fine-tuning values
  lr: 2.0e-5
  warmup_steps: 200
  weight_decay: 0.1
