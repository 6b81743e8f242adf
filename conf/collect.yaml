# python -m vidar collect: record scripted demonstrations in the simulator as ACT-layout HDF5 episodes.
defaults:
  - hydra/vidar: plain
  - render: sim
  - _self_

task: transfer_cube        # transfer_cube | insertion
episodes: 50               # successful episodes to keep (failed expert seeds are skipped)
out: data/${task}          # episode_0000.hdf5 ... and collect.json; rerun to resume
split: clean               # clean | unseen_background | randomized
seed: 0                    # first seed; episode i uses seed + i (later when seeds fail)
height: ${render.height}   # per-camera render size (conf/render/sim.yaml)
width: ${render.width}
frame_stride: ${render.frame_stride}   # keep every k-th 50 Hz step: 5 -> 10 Hz (the video model works at 8 fps)
instruction: null          # null = the task's default instruction
max_attempts: 10           # stop after this many failed seeds in a row
progress: true

hydra:
  job:
    name: collect
  help:
    header: |
      vidar collect: record scripted expert demonstrations in the MuJoCo ALOHA simulator into out=DIR
      (one ACT-layout HDF5 file per successful episode, plus collect.json). Rerun to resume.
    footer: |
      Examples:
        python -m vidar collect task=transfer_cube episodes=50 out=data/transfer_cube
        python -m vidar collect task=insertion split=randomized out=data/insertion_rand
