# @package _global_
# What embodied pre-training buys (issue 13, part 2): the video model fine-tuned on N clean transfer-cube
# demonstrations, from random initialisation (stage=[finetune]) or after pre-training on a mixture of
# other tasks and scenes (32 insertion and randomized transfer-cube episodes: more than the target), with
# the same fine-tuning budget. Scored on 4 held-out target episodes (val/loss: the flow loss;
# val/imagined_psnr, val/imagined_l1: imagined frames against the expert's real ones) and by the Vidar
# policy's success in the simulator, decoded by the IDM of callbacks.aloha_eval.idm_run.
# N is the number of target episodes before the 4 held-out ones in data.episodes (seeds 16-19 for every N):
#   python -m vidar train experiment=fewshot "data.episodes=[0,1,2,3,16,17,18,19]" stage=[finetune] \
#       callbacks.aloha_eval.idm_run=IDM_RUN hydra.run.dir=RUN            # N = 4, no pre-training
#   python -m vidar train experiment=fewshot "data.episodes=[0,1,2,3,16,17,18,19]" stage.pretrain.max_steps=2000 \
#       callbacks.aloha_eval.idm_run=IDM_RUN hydra.run.dir=RUN            # N = 4, pre-trained
# bench/fewshot.py runs N = 4, 8, 16 both ways.
defaults:
  - override /callbacks: sim_eval

target: video

data:
  root: ${data.cache}/sim/fewshot/transfer_cube_clean
  generate: {kind: sim, task: transfer_cube, episodes: 20, split: clean, seed: 0, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  episodes: [0, 1, 2, 3, 16, 17, 18, 19]   # N = 4, then the 4 held out
  val_episodes: 4
  mixture:
    - root: ${data.cache}/sim/fewshot/insertion
      generate: {kind: sim, task: insertion, episodes: 16, split: clean, seed: 0, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
    - root: ${data.cache}/sim/fewshot/transfer_cube_randomized
      generate: {kind: sim, task: transfer_cube, episodes: 16, split: randomized, seed: 1000, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  idm_eval: null

video:
  val_samples: 4           # imagined-frame error over 4 held-out clips

stage:                     # (pre-training's budget is given on the command line, stage.pretrain.max_steps=2000:
  finetune:                # a stage named here would be added back to stage=[finetune])
    max_steps: 1000        # the same fine-tuning budget with and without pre-training

trainer:
  val_check_interval: 250
  limit_val_batches: 1.0
  enable_progress_bar: false

callbacks:
  checkpoint:
    every_n_train_steps: 250
  aloha_eval:
    episodes: 10
    idm_run: ???           # a trained IDM run (e.g. bench/idm_regime.py's best): the policy's decoder
