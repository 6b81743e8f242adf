# SLURM through hydra-submitit-launcher (pip install "vidar[slurm]"): one job per multirun point, one task
# per GPU (Lightning reads the rank from SLURM), e.g.
#   python -m vidar train -m hydra/launcher=slurm trainer=ddp trainer.devices=8 trainer.num_nodes=2 \
#     hydra.launcher.partition=gpu hydra.launcher.timeout_min=1440
defaults:
  - submitit_slurm

tasks_per_node: ${trainer.devices}
nodes: ${oc.select:trainer.num_nodes,1}
gpus_per_node: ${trainer.devices}      # null for CPU-only jobs
cpus_per_task: 8             # CPU cores per task (data loading workers)
mem_gb: null
timeout_min: 1440
partition: null
account: null
qos: null
constraint: null
signal_delay_s: 120
max_num_timeout: 0          # resubmissions after a timeout (runs resume from their last checkpoint)
setup: null                 # shell lines run before srun, e.g. ["source .venv/bin/activate"]
