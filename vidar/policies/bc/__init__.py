"""`bc`: a small ACT-style action-chunking transformer trained directly on the demonstrations (`train
target=bc`), the baseline the video prior is measured against."""

from vidar.policies.bc.policy import BCPolicy, build

__all__ = ["BCPolicy", "build"]
