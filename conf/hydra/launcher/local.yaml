# Each multirun point as a local process through hydra-submitit-launcher (pip install "vidar[slurm]"):
#   python -m vidar train -m hydra/launcher=local video.timestep_shift=1.0,3.0
# It is the plugin's submitit_local with every job's submitit logs in one folder made before any job
# starts: with the plugin's default folder (.submitit/%j) submitit's local controller can open its job's
# log before the submitting process has created that job's folder, a race a loaded machine loses
# (FileNotFoundError: .submitit/<job id>/<job id>_0_log.out).
defaults:
  - submitit_local

submitit_folder: ${hydra.sweep.dir}/.submitit
