"""Names vidar reserves for parts that later work will build; choosing one is a clear error."""

from __future__ import annotations

from typing import Any, NoReturn

from vidar.errors import PluginError

_PLANNED = {
    "clip": "the CLIP reranker",
    "vlm": "the vision-language-model reranker",
}


def _not_built(name: str) -> Any:
    def factory(**_: Any) -> NoReturn:
        raise PluginError(
            f"'{name}' is registered but not built yet: {_PLANNED[name]}. "
            "Run `python -m vidar list` to see the available choices."
        )

    factory.__name__ = name
    return factory


clip = _not_built("clip")
vlm = _not_built("vlm")
