# Embedded default: scripted demonstrations from the MuJoCo ALOHA simulator, collected on first use
# into ${data.cache} (reused afterwards), so `python -m vidar train` needs no download.
cache: ${oc.env:VIDAR_CACHE,'~/.cache/vidar'}
root: ${data.cache}/sim/transfer_cube     # target demonstrations: ACT HDF5 files or a LeRobot dataset
format: auto                              # auto (told by the folder) | hdf5 (ACT's layout) | lerobot (a local
                                          # LeRobot dataset, codebase v2.0 / v2.1 / v3.0; `convert` writes one)
cameras: null                             # {view: stored key, [keys] or {key, role}}: which camera feeds each view
                                          # (a mapped key the data lacks is an error) and its prompt text; null: the
                                          # one named like the view or an alias (cam_high, observation.images.cam_high
                                          # or .top -> top); views nothing feeds are black. Sources inherit it
episodes: null                            # indices of the target episodes to use; null: all
instruction: null                         # used when an episode records none (ACT's recorder)
embodiment: auto                          # a registered robot (aloha, aloha_real, a plugin's; `python -m vidar list embodiment`),
                                          # or auto: the data's own (an HDF5 file's attribute, else aloha; a LeRobot
                                          # dataset's meta/info.json: robot type, cameras, state and action names, fps)
robot: null                               # the robot's text in the prompt (null: the embodiment's)
keys: null                                # LeRobot feature names of {state, action} (null: observation.state, action)
generate:                                 # collect the missing episodes; null: a missing folder is an error
  kind: sim
  task: transfer_cube
  episodes: 8
  split: clean
  seed: 0
  height: ${render.height}
  width: ${render.width}
  frame_stride: ${render.frame_stride}    # conf/render/sim.yaml: 10 Hz stored; clips are taken at data.fps
mixture:                                  # embodied pre-training: other tasks and scenes, in proportion to size
  - root: ${data.cache}/sim/insertion
    weight: null
    generate: {kind: sim, task: insertion, episodes: 4, split: clean, seed: 0, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  - root: ${data.cache}/sim/transfer_cube_randomized
    weight: null
    generate: {kind: sim, task: transfer_cube, episodes: 4, split: randomized, seed: 1000, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
idm_eval:                                 # held-out splits the IDM is scored on (idm/metrics.json), by name;
                                          # data.idm_eval=null turns them off (nothing collected or scored)
  clean:
    root: ${data.cache}/sim/heldout/transfer_cube_clean
    generate: {kind: sim, task: transfer_cube, episodes: 2, split: clean, seed: 500, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  unseen_background:
    root: ${data.cache}/sim/heldout/transfer_cube_unseen_background
    generate: {kind: sim, task: transfer_cube, episodes: 2, split: unseen_background, seed: 600, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
  randomized:
    root: ${data.cache}/sim/heldout/transfer_cube_randomized
    generate: {kind: sim, task: transfer_cube, episodes: 2, split: randomized, seed: 2000, height: '${render.height}', width: '${render.width}', frame_stride: '${render.frame_stride}'}
num_frames: 8            # frames per clip, the first one is the conditioning observation
fps: 10                  # clips at the stored 10 Hz (frame_stride 5); the paper uses 8 where the stored rate allows
height: 72               # aggregated frame (640x720 at full scale)
width: 64
batch_size: 4
num_workers: 0
episode_cache_mb: 0     # MB of whole aggregated episodes each loader worker keeps (least recently used
                        # dropped first); 0 reads only each clip's frames from the files (~1.3 MB a 720x640 frame)
val_episodes: 1
samples_per_episode: 8
