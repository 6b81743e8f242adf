# python -m vidar export run=RUN: a trained run's video model as a diffusers-format folder (wan22, hunyuan):
# the fine-tuned transformer/, and the frozen parts linked to (or, for the tiny preset, saved from) their origin.
# Load it back with backbone.pretrained=<out>, or in diffusers with from_pretrained.
defaults:
  - hydra/vidar: plain
  - _self_

run: ???          # a `python -m vidar train` run folder
stage: null       # which video stage; null = the run's last
pretrained: null  # the run's backbone.pretrained, when its weights folder moved
out: null         # the folder to write; null = this command's run folder (outputs/export/<date>)

hydra:
  job:
    name: export
