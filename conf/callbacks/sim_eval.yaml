# The default callbacks plus the ALOHA simulator evaluation (vidar.callbacks.AlohaEvalCallback):
# the IDM is judged as a `replay` policy (the expert's frames through the IDM being trained), and the
# video model as the full Vidar policy (pi = I o G, K candidates reranked) with the run's own IDM, which
# `target=all` trains first (or idm_run=RUN's). It runs at the end of each stage (and every N steps).
defaults:
  - default
  - _self_

aloha_eval:
  _target_: vidar.callbacks.AlohaEvalCallback
  policy_factory:
    _target_: vidar.callbacks.RunPolicyFactory
    data: ${data}                   # the IDM's input size, the clip rate and the embodiment
    frame_stride: 1                 # replay: the IDM sees every k-th 50 Hz step
    camera_height: ${callbacks.aloha_eval.camera_height}   # replay records the expert at the render size
    camera_width: ${callbacks.aloha_eval.camera_width}
    policy:                         # the Vidar policy's settings (conf/policy/vidar.yaml has them all)
      candidates: 3                 # K (the paper: 3)
      reranker: ${reranker}
      mode: open_loop               # each imagined clip executed whole, then the next plan (cheap enough for CPUs)
      replan_every: null
      sampler: unipc
      steps: 10
      guidance_scale: null          # null: the run's video.guidance_scale
  task: transfer_cube
  split: clean
  episodes: 10                    # enough for a success rate to mean something (the default run: 6-7 min each)
  seed: 100000                    # far from collection seeds (0, 1, ...)
  camera_height: ${render.height}   # per-camera render size: the training episodes'
  camera_width: ${render.width}
  max_steps: 400
  video_episodes: 1
  video_stride: 2                 # one video frame every N steps
  video_view: all                 # all (three views aggregated) | top
  instruction: null               # null = the task's default instruction
  stop_on_success: true
  every_n_steps: null             # also evaluate every N optimizer steps; null: only at the end of a stage
  at_train_end: true
  skip_stages: [pretrain]         # stage folders not evaluated (pre-training is on other tasks)
  episode_budget_s: 3600          # longest one episode may take: trainer=ddp's collectives wait episodes x this
  idm_run: null                   # a run whose IDM decodes the video model's frames; null = this run's idm/
