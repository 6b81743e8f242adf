# Keep both arms still (vidar_example_plugin.policy.HoldPolicy): python -m vidar eval policy=hold
name: hold
chunk: 50
