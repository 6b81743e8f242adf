# @package hydra
# What every vidar command shares (each names its job, and its help's header and footer): a run folder per
# invocation under outputs/<command>/, a sweep folder per multirun, no chdir, and the help page's layout.
run:
  dir: outputs/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: multirun/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
help:
  app_name: vidar ${hydra.job.name}
  template: |
    ${hydra.help.header}
    == Config groups (choose with group=option) ==
    $APP_CONFIG_GROUPS
    == Config ==
    $CONFIG
    ${hydra.help.footer}
