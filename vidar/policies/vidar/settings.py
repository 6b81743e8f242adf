"""The Vidar policy's settings, typed and checked once when the policy is built.

The defaults have one home, conf/policy/vidar.yaml: a node that sets only some keys (the training
callback's, a test's) is completed from that file, a key the file does not have is an error naming the
known ones, and each value is checked for its type, so a typo or a wrong value stops the build rather
than a plan an hour later.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

from vidar.errors import ConfigError
from vidar.typed import as_mapping, typed, typed_value
from vidar.paths import shipped_config

MODES = ("open_loop", "receding_horizon")
"""open_loop: each imagined clip executed whole; receding_horizon: `replan_every` frames, then plan again."""

SHIPPED = ("policy", "vidar.yaml")
"""Where the defaults live, under vidar's config folder."""


@dataclass(frozen=True)
class VidarSettings:
    """conf/policy/vidar.yaml's keys (its comments say what each does)."""

    name: str
    run: str | None
    idm_run: str | None
    stage: str | None
    pretrained: str | None
    candidates: int
    reranker: dict[str, Any] | None
    mode: str
    replan_every: int | None
    num_frames: int | None
    sampler: str | None
    eta: float
    steps: int | None
    guidance_scale: float | None
    shift: float | None
    max_batch: int | None
    device: str
    precision: str
    idm_precision: str
    seed: int
    smooth_frames: int

    @classmethod
    def from_node(cls, node: DictConfig | dict[str, Any] | None) -> VidarSettings:
        """The settings a policy node gives, completed from the shipped defaults and checked."""
        given = as_mapping(node)
        defaults = OmegaConf.to_container(shipped_config(*SHIPPED), resolve=False)
        values = {**defaults, **given}
        if "reranker" not in given:  # the shipped default is the command's `reranker` group: ${reranker}
            if typed_value("policy.candidates", values.get("candidates"), "int") != 1:
                raise ConfigError("policy=vidar with K > 1 candidates needs policy.reranker (a node with `name`, e.g. "
                                  "{name: heuristic}; the commands set it from their reranker= group), or candidates=1")
            values["reranker"] = None  # K = 1: nothing to rank
        return typed(cls, values, "policy", source="conf/policy/vidar.yaml")

    def check_mode(self) -> None:
        """A mode vidar knows (the policy checks its numbers itself)."""
        if self.mode not in MODES:
            raise ConfigError(f"policy.mode must be one of {', '.join(MODES)}, got {self.mode!r}")

