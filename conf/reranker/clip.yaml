# CLIP image-text agreement of sampled frames with the instruction (vidar.rerank.clip), from a local
# transformers CLIPModel folder: reranker=clip reranker.pretrained=/models/clip-vit-base-patch32
name: clip
pretrained: null     # a save_pretrained folder (config.json, weights, tokenizer); nothing is downloaded
params:
  pretrained: ${reranker.pretrained}
  frames: 6          # uniformly sampled generated frames per candidate
  device: auto
  template: "{instruction}"
