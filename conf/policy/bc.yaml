# The direct visuomotor baseline (vidar.policies.bc): a small ACT-style action-chunking transformer trained by
# `python -m vidar train target=bc`; python -m vidar eval policy=bc policy.run=outputs/train/<date>
name: bc
run: null            # a `python -m vidar train target=bc` run (bc/weights.safetensors)
execute_steps: null  # control steps run from each predicted chunk before the next; null = half the chunk
device: auto         # auto = cuda when available, else cpu
