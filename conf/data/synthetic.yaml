# Synthetic ALOHA-like episodes rendered with numpy on first use (into ${data.cache}): no simulator,
# fast; the tests train on these (data=synthetic).
cache: ${oc.env:VIDAR_CACHE,'~/.cache/vidar'}
root: ${data.cache}/synthetic/target      # target demonstrations: ACT HDF5 files or a LeRobot dataset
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
generate:                                 # make the missing episodes; null: a missing folder is an error
  kind: synthetic
  episodes: 6
  num_steps: 100
  seed: 0
  style: 0
  instruction: move both arms to the goal
mixture:                                  # pre-training datasets; weight null = in proportion to size
  - root: ${data.cache}/synthetic/mix_a
    weight: null
    generate: {kind: synthetic, episodes: 4, num_steps: 100, seed: 100, style: 1, instruction: wave both arms}
  - root: ${data.cache}/synthetic/mix_b
    weight: null
    generate: {kind: synthetic, episodes: 4, num_steps: 100, seed: 200, style: 2, instruction: reach forward}
idm_eval: {}                              # held-out splits the IDM is scored on, by name: {NAME: {root, generate}}
num_frames: 8            # frames per clip, the first one is the conditioning observation
fps: 10                  # clips at 50/5 Hz (rates that do not divide the stored one are resampled; paper: 8)
height: 72               # aggregated frame (640x720 at full scale)
width: 64
batch_size: 4
num_workers: 0
episode_cache_mb: 0     # MB of whole aggregated episodes each loader worker keeps (least recently used
                        # dropped first); 0 reads only each clip's frames from the files (~1.3 MB a 720x640 frame)
val_episodes: 1
samples_per_episode: 8
