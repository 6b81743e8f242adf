# The Vidar policy, pi = I o G with test-time scaling (vidar.policies.vidar):
# python -m vidar eval policy=vidar policy.run=outputs/train/<date> reranker=action
name: vidar
run: null              # a `python -m vidar train` run with a video model (video/<stage>/weights.safetensors)
idm_run: null          # the run whose IDM decodes the frames; null = run
stage: null            # which video stage; null = the run's last
pretrained: null       # backbone.pretrained of the run, when its weights folder moved
candidates: 4          # K imagined futures per plan, one batched call (the paper: 3); reranker=none makes it 1
reranker: ${reranker}  # the command's reranker (reranker=heuristic|action|none|...)
mode: receding_horizon # open_loop (execute the whole video, then plan again) | receding_horizon
replan_every: null     # receding_horizon: frames executed before the next plan; null = half the clip
num_frames: null       # planned horizon in frames, the observation included; null = the run's data.num_frames
sampler: null          # euler | unipc; null = the run's video.sampler
eta: 0.0               # euler only: > 0 samples stochastically (DDIM's eta; 1: ancestral, DDPM); 0 = the ODE
steps: null            # sampling steps; null = the run's video.sample_steps
guidance_scale: null   # null = the run's video.guidance_scale
shift: null            # null = the run's video.sample_shift
max_batch: null        # network rows per sampling call (K x 2 with guidance); null = all candidates at once
device: auto           # auto = cuda when available, else cpu
precision: auto        # sampling: auto (bf16 autocast on GPU, fp32 on CPU) | 32 | bf16
idm_precision: "32"    # IDM inference: "32" or bf16
seed: 0                # candidate k of chunk c in the episode of scene seed s uses seed + 1000 s + K c + k
smooth_frames: 1       # each executed action the mean of the IDM's reads of this many imagined frames centred on it (odd; 1: none)
