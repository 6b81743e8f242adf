"""Conditioning G on the robot's joint state (`video.state_conditioning`): one token beside the prompt's.

The video model sees the first observation and the instruction; with state conditioning it also sees the joint
state at that observation (qpos), as the paper's G sees the proprioceptive trace. The state, standardised by the
target's training statistics, goes through a small MLP into one extra token of the text condition, so every
backbone that cross-attends to text tokens takes it without a change of its own. The token stays in the
unconditional branch of classifier-free guidance too: like the first frame it is an observation, and guidance
sharpens the instruction alone.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vidar.backbones.base import Backbone, TextCondition
from vidar.errors import ConfigError

NO_CLIP_STATES = ("video.state_conditioning=true needs clips with joint states, and {clips} carry none (a source "
                  "without qpos, or robots of different state sizes); train on the target alone (stage=[finetune]) "
                  "or set video.state_conditioning=false")
"""The error for clips without qpos under state conditioning; `clips` names them."""


class StateEncoder(nn.Module):
    """Joint states [B, state_dim] -> one conditioning token [B, 1, token_dim].

    `mean` / `std` standardise the state (the target's training states; saved with the weights as buffers).
    """

    def __init__(self, state_dim: int, token_dim: int, mean: Tensor | None = None, std: Tensor | None = None,
                 hidden: int | None = None) -> None:
        super().__init__()
        if int(state_dim) < 1 or int(token_dim) < 1:
            raise ConfigError(f"state conditioning needs a state and a token of at least one entry, got "
                              f"state_dim={state_dim}, token_dim={token_dim}")
        self.state_dim, self.token_dim = int(state_dim), int(token_dim)
        mean = torch.zeros(self.state_dim) if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        std = torch.ones(self.state_dim) if std is None else torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != (self.state_dim,) or std.shape != (self.state_dim,):
            raise ConfigError(f"state statistics must have {self.state_dim} entries, got mean {tuple(mean.shape)} "
                              f"and std {tuple(std.shape)}")
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clamp_min(1e-3).clone())  # a joint that never moves is not divided by 0
        width = int(hidden or self.token_dim)
        self.net = nn.Sequential(nn.Linear(self.state_dim, width), nn.SiLU(), nn.Linear(width, self.token_dim))

    def forward(self, state: Tensor) -> Tensor:
        if state.dim() != 2 or state.shape[1] != self.state_dim:
            raise ConfigError(f"this video model conditions on {self.state_dim}-dim joint states [B, {self.state_dim}]"
                              f", got {tuple(state.shape)}")
        x = (state.to(self.mean) - self.mean) / self.std
        return self.net(x)[:, None]

    def append(self, text: TextCondition, state: Tensor) -> TextCondition:
        """`text` with the state's token after its tokens (one state per row)."""
        if len(state) != len(text):
            raise ConfigError(f"{len(state)} joint states for {len(text)} prompts; give one each")
        token = self(state).to(text.tokens.dtype)
        mask = torch.ones(len(text), 1, dtype=torch.bool, device=text.mask.device)
        return TextCondition(torch.cat([text.tokens, token], dim=1), torch.cat([text.mask, mask], dim=1), text.pooled)


def text_token_dim(backbone: Backbone) -> int:
    """The width of the backbone's text tokens (what the state token must match): one empty prompt encoded."""
    with torch.no_grad():
        return int(backbone.encode_text([""]).tokens.shape[-1])


def state_statistics(states: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and standard deviation per joint of training states [N, state_dim]."""
    if states.dim() != 2 or len(states) == 0:
        raise ConfigError(f"state conditioning needs the training clips' joint states [N, D], got {tuple(states.shape)}")
    states = states.float()
    return states.mean(0), states.std(0, unbiased=False)
