# @package _global_
# idm_table4 with the realistic variant the paper's real data implies: the training demonstrations come
# from several backgrounds (60 clean + 60 `randomized` transfer-cube episodes, mixed by size), and
# `unseen_background` stays held out.
#   python -m vidar train experiment=idm_table4_backgrounds idm=midm hydra.run.dir=RUN
defaults:
  - idm_table4

idm:
  train:
    extra_data:
      - root: ${data.cache}/sim/table4/transfer_cube_randomized
        generate: {kind: sim, task: transfer_cube, episodes: 60, split: randomized, seed: 1000, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
