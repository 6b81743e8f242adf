# How the MuJoCo ALOHA simulator renders and records, for every command that renders (train's data and
# evaluation, eval, collect): one home for the size, overridable as render.height=... on any of them.
# The library's Python defaults (vidar/rendering.py) are read from this file.
height: 120        # per-camera render size
width: 160
frame_stride: 5    # recorded episodes keep every k-th 50 Hz step: 5 -> 10 Hz
