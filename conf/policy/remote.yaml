# A policy served by `python -m vidar serve` (or any openpi-protocol server) on another machine:
# python -m vidar eval policy=remote policy.url=ws://GPU_HOST:8000
name: remote
url: ws://127.0.0.1:8000
api_key_env: VIDAR_API_KEY # the environment variable holding the server's API key (sent when set)
cameras:                   # the simulator's views -> the camera names the server expects
  top: cam_high
  left_wrist: cam_left_wrist
  right_wrist: cam_right_wrist
image_layout: hwc          # hwc | chw (both accepted by vidar serve)
timeout_s: 300             # a reply later than this closes the connection (it can never answer the next request)
connect_timeout_s: 30
resume_on_reconnect: false # a connection lost mid-episode: false = an error (the server would start a new episode);
                           # true = send this episode's context again (for policies that plan from the observation)
