"""Lightning callbacks of vidar: the ALOHA simulator evaluation."""

from vidar.callbacks.aloha_eval import AlohaEvalCallback, IDMReplayFactory, RunPolicyFactory

__all__ = ["AlohaEvalCallback", "IDMReplayFactory", "RunPolicyFactory"]
