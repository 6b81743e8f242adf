"""The Vidar policy's settings, typed and checked once when the policy is built.

The defaults have one home, conf/policy/vidar.yaml: a node that sets only some keys (the training
callback's, a test's) is completed from that file, a key the file does not have is an error naming the
known ones, and each value is checked for its type, so a typo or a wrong value stops the build rather
than a plan an hour later.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from omegaconf import DictConfig, OmegaConf

from vidar.errors import ConfigError
from vidar.nodes import plain
from vidar.paths import config_dir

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
    steps: int | None
    guidance_scale: float | None
    shift: float | None
    max_batch: int | None
    device: str
    precision: str
    idm_precision: str
    seed: int

    @classmethod
    def from_node(cls, node: DictConfig | dict[str, Any] | None) -> VidarSettings:
        """The settings a policy node gives, completed from the shipped defaults and checked."""
        given = plain(node) if OmegaConf.is_config(node) else dict(node or {})
        defaults = OmegaConf.to_container(OmegaConf.load(config_dir().joinpath(*SHIPPED)), resolve=False)
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ConfigError(f"policy=vidar has no key(s) {', '.join(unknown)}; its keys are: {', '.join(known)} "
                              "(conf/policy/vidar.yaml)")
        values = {**defaults, **given}
        if "reranker" not in given:  # the shipped default is the command's `reranker` group: ${reranker}
            if _typed("candidates", values.get("candidates"), "int") != 1:
                raise ConfigError("policy=vidar with K > 1 candidates needs policy.reranker (a node with `name`, e.g. "
                                  "{name: heuristic}; the commands set it from their reranker= group), or candidates=1")
            values["reranker"] = None  # K = 1: nothing to rank
        return cls(**{name: _typed(name, values.get(name), spec.type) for name, spec in known.items()})

    def check_mode(self) -> None:
        """A mode vidar knows (the policy checks its numbers itself)."""
        if self.mode not in MODES:
            raise ConfigError(f"policy.mode must be one of {', '.join(MODES)}, got {self.mode!r}")


def _typed(name: str, value: Any, annotation: str) -> Any:
    """`value` as the field's type (`int`, `float | None`, ...); a value of another kind is a ConfigError."""
    kinds = [k.strip() for k in str(annotation).split("|")]
    if value is None:
        if "None" in kinds:
            return None
        raise ConfigError(f"policy.{name} must be set (a {kinds[0]}), got null")
    kind = kinds[0]
    if kind.startswith("dict"):
        if isinstance(value, dict):
            return value
        raise ConfigError(f"policy.{name} must be a mapping (e.g. {{name: heuristic}}), got {value!r}")
    if kind == "str":
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
    elif kind == "int":
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif kind == "float":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    raise ConfigError(f"policy.{name} must be {'a' if kind != 'int' else 'an'} {kind}"
                      f"{' or null' if 'None' in kinds else ''}, got {value!r}")
