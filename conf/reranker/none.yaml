# No test-time scaling: the policy samples one candidate (K = 1) and executes it.
name: none
params: {}
