# python -m vidar serve policy=vidar policy.run=RUN: a policy behind openpi's websocket + msgpack protocol,
# so a robot's computer (openpi-client's WebsocketClientPolicy, or `eval policy=remote`) asks it for actions.
defaults:
  - hydra/vidar: command
  - policy: scripted
  - reranker: heuristic       # what policy=vidar ranks its K candidates with
  - _self_

host: 127.0.0.1               # 0.0.0.0 serves other machines, and then an API key is required
port: 8000                    # 0 = any free port (the URL is printed)
api_key_env: VIDAR_API_KEY    # the environment variable holding the API key (required off loopback, checked
                              # whenever set); the key itself never enters a config, a log or a reply
cameras: null                 # {client camera name: policy view} (null ignores one); null: the client embodiment's
                              # cameras in order (for aloha openpi's cam_high, cam_left_wrist, cam_right_wrist)
require_all_cameras: true     # a request missing one of the cameras above is an error (false: that view is black)
camera_height: null           # resize every camera frame to this size first; null = as sent (the vidar policy
camera_width: null            # resizes into its own unified frame; a real ALOHA's 480x640 is fine)
prompt: null                  # the instruction of a request without `prompt`; null = `prompt` is required
task: transfer_cube           # the episode a client starts without sending `episode` (openpi-client): task,
seed: 0                       # scene seed and split the policy's reset() is told
split: clean
embodiment: null              # the client's robot: null = the policy's own (a run's embodiment.json); aloha_real =
                              # openpi's real-ALOHA runtime (grippers converted, see docs/embodiments.md)
max_batch: 1                  # concurrent requests acted on in one call (one batched sampling call for policy=vidar)
max_clients: 64               # more connections are closed with "try again later"
max_message_mb: 16            # a larger request gets an error reply; beyond 4x the connection is closed
max_requests: null            # stop after this many answered requests (error replies do not count; tests,
                              # benchmarks); null = serve until Ctrl-C or SIGTERM
idle_timeout_s: 300           # a client that sends nothing for this long is closed and its slot freed; null: never
max_mb_per_s: 64              # per connection: a client sending more MB a second waits (bursts: 1 s or 1 message
                              # of max_message_mb); three 480x640 cameras at 10 Hz are 9 MB/s. null: no limit

hydra:
  job:
    name: serve
  help:
    header: |
      vidar serve: answer robots (openpi-client's WebsocketClientPolicy, or `vidar eval policy=remote`) over
      websockets + msgpack with a policy's action chunks. GET /healthz tells whether the server is up.
    footer: |
      Examples:
        python -m vidar serve policy=vidar policy.run=outputs/train/<date> reranker=action
        VIDAR_API_KEY=... python -m vidar serve host=0.0.0.0 port=8000 policy=vidar policy.run=RUN max_batch=4
        python -m vidar eval policy=remote policy.url=ws://GPU_HOST:8000   # on the robot's computer
