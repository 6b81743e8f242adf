# python -m vidar convert src=DIR out=DIR: episodes between ACT's HDF5 layout and LeRobot's dataset format,
# both ways (HDF5 -> LeRobot v3.0; LeRobot v2.0 / v2.1 / v3.0 -> HDF5). `out` must be new (or empty): the
# dataset is built beside it and renamed into place when complete, so nothing half-written is left.
defaults:
  - hydra/vidar: plain
  - _self_

src: ???            # an ACT HDF5 folder (*.hdf5) or a local LeRobot dataset (meta/info.json)
out: ???            # the new dataset folder
to: null            # lerobot | hdf5; null = the other format than src's
instruction: null   # task text for episodes that record none (ACT's recorder)
embodiment: aloha   # for episodes that record none
fps: null           # rate of HDF5 files that record none (ACT's recorder records 50 Hz without saying)
part_steps: 64      # steps read and written at a time (memory: part_steps x cameras x one frame)
lerobot:            # writing LeRobot v3.0, with LeRobot's own defaults
  codec: libsvtav1  # AV1 (yuv420p) as LeRobot encodes; libx264 for h264
  crf: 30
  gop: 2            # a keyframe every 2 frames: random access decodes at most one extra frame
  chunks_size: 1000
  data_files_size_in_mb: 100
  video_files_size_in_mb: 200

hydra:
  job:
    name: convert
