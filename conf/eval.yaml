# python -m vidar eval: roll a policy out in the MuJoCo ALOHA simulator on fixed seeds.
defaults:
  - hydra/vidar: command
  - render: sim
  - policy: scripted
  - reranker: heuristic    # what policy=vidar ranks its K candidates with (heuristic | progress | action | random | none | clip | vlm)
  - _self_

task: transfer_cube        # transfer_cube | insertion
split: clean               # clean | unseen_background | randomized
episodes: 10
seed: 100000               # episode k uses seed + k; far from collection seeds (0, 1, ...)
instruction: null          # null = the task's default instruction
camera_height: ${render.height}   # per-camera render size (conf/render/sim.yaml): the training episodes'
camera_width: ${render.width}
max_steps: 400             # simulator steps per episode (50 Hz)
stop_on_success: false     # end an episode once the top reward stage is reached
video_episodes: 2          # the first N rollouts are written as mp4 (videos/)
video_stride: 2            # one video frame every N steps (50/N fps)
video_view: all            # all (three views aggregated) | top
progress: true

hydra:
  job:
    name: eval
  help:
    header: |
      vidar eval: run a policy (policy=scripted|replay|vidar) in the MuJoCo ALOHA simulator on seeds seed, seed+1, ...
      and write results.json (success rate, reward-stage rates) and mp4 rollouts into the run folder.
    footer: |
      Examples:
        python -m vidar eval policy=scripted task=transfer_cube episodes=10
        python -m vidar eval policy=replay policy.run=outputs/train/<date> task=insertion split=randomized
        python -m vidar eval policy=vidar policy.run=outputs/train/<date> reranker=action policy.candidates=4
