# python -m vidar generate run=RUN_DIR: imagine videos with a trained run's video model.
defaults:
  - hydra/vidar: command
  - reranker: heuristic   # scores the K candidates (generate.json: scores, chosen); none: no ranking
  - _self_

run: ???             # a `python -m vidar train` run folder (holds config.yaml and video/<stage>/weights.safetensors)
stage: null          # which stage's weights; null = the last stage of that run
episode: null        # whose first frame conditions the video: an HDF5 episode file, or the index of one of
                     # the run's target episodes (any format); null = the first
instruction: null    # task text; null = the episode's instruction
samples: 3           # K candidates, one batched call, seeds seed..seed+K-1
seed: 0
num_frames: null     # null = the run's data.num_frames
steps: null          # null = the run's video.sample_steps
guidance_scale: null # null = the run's video.guidance_scale
shift: null          # null = the run's video.sample_shift
sampler: null        # euler | unipc; null = the run's video.sampler
max_batch: null      # network rows per sampling call; null = all candidates at once
idm_run: null        # the run whose IDM decodes candidates for reranker=action; null = run
pretrained: null     # the run's backbone.pretrained, when its weights folder moved
device: auto
hydra:
  job:
    name: generate
  help:
    header: |
      vidar generate: imagine K future videos from an episode's first observation with a trained run.
    footer: |
      Example: python -m vidar generate run=outputs/train/2026-12-11_10-00-00 samples=3
