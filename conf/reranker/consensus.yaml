# Keep the candidate whose IDM-decoded trajectory is closest to the other candidates' (the medoid of the K
# samples: vidar.rerank.consensus); needs no external weights. Use K >= 3.
name: consensus
params:
  weights: {agreement: 1.0}
