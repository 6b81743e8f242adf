# A uniformly random pick among the K candidates (vidar.rerank.random_pick): the control any reranker must
# beat at the same K (K candidates picked at random are K = 1 with other seeds).
name: random
params:
  seed: 0
