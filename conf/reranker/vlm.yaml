# A vision-language model ranks the K candidates (vidar.rerank.vlm), as the paper does with GPT-4o, through any
# OpenAI-compatible chat-completions endpoint: OpenAI, or vLLM / Ollama serving a VLM locally, e.g.
# reranker=vlm reranker.params.base_url=http://gpu-box:8000/v1 reranker.params.model=Qwen/Qwen2.5-VL-7B-Instruct
# pip install -e ".[vlm]"; the key is read from the environment variable api_key_env (unset at build: an error),
# never from a config.
name: vlm
params:
  model: gpt-4o
  base_url: null            # null = OpenAI's API
  api_key_env: OPENAI_API_KEY
  frames: 6                 # uniformly sampled frames per candidate (the paper: 5-7)
  timeout: 60.0             # seconds per request
  max_retries: 2            # further attempts after a failed or unusable reply, with exponential backoff
  backoff: 1.0              # seconds before the first retry
  max_tokens: 16
  detail: low               # image detail the endpoint is asked for
  fallback: heuristic       # who decides when no usable answer comes (heuristic | none); counted in `fallbacks`
  on_error: fallback        # fallback | raise: a ranking the endpoint cannot give is an error instead
  max_calls_kept: 256       # the latest calls kept in `calls` (a long-running server keeps only these)
