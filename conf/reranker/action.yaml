# Score each candidate by the trajectory the IDM decodes from it: smoothness and joint limits
# (vidar.rerank.action); needs no external weights, so it works in the simulator.
name: action
params:
  weights: {velocity: 0.0, acceleration: 1.0, jerk: 1.0, limits: 10.0}
