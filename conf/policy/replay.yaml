# Judge a trained IDM alone: the expert's rendered frames go through the IDM, its actions run
# (vidar.policies.replay.ReplayPolicy). python -m vidar eval policy=replay policy.run=outputs/train/<date>
name: replay
run: null           # a `python -m vidar train` run folder with idm/weights.safetensors and config.yaml
height: null        # IDM input (aggregated frame) size; null = the run's data.height / data.width
width: null
camera_height: null # resolution the expert's cameras are rendered at; null = the top view's region
camera_width: null
frame_stride: 1     # IDM sees every k-th frame (50/k Hz); actions between frames are interpolated
chunk: 100
device: auto        # auto = cuda when available, else cpu
precision: "32"      # IDM inference: "32" or bf16 (bfloat16 autocast, ~2x faster on CPUs with AMX)
