# @package hydra
# `command`, for a command without config groups of its own: its help page lists none.
defaults:
  - command
help:
  template: |
    ${hydra.help.header}
    == Config ==
    $CONFIG
    ${hydra.help.footer}
