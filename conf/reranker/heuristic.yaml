# Model-free reranker on pixels: abrupt patches, first-frame agreement, cross-view motion, smoothness
# (vidar.rerank.heuristic). Each term is 0 at best; the score is their weighted sum.
name: heuristic
params:
  patch: 8
  eps: 1.0e-3
  weights: {abrupt: 1.0, first_frame: 1.0, views: 0.5, smooth: 1.0}
