"""Which stored camera feeds each of an embodiment's views, in any episode format.

A camera map is {view: stored key or [keys]}: the first key present in an episode feeds the view. Without
one, a view is fed by the stored camera named like it or like one of its aliases (ALOHA's `top` by
`cam_high` or `top`); a format whose keys carry a prefix (LeRobot's `observation.images.`) passes it, so
`observation.images.cam_high` feeds `top` too. Views nothing feeds are black.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from vidar.data.embodiment import EmbodimentSpec
from vidar.errors import DataError

log = logging.getLogger(__name__)

CameraMap = Mapping[str, Sequence[str]]


def parse_camera_map(node: Mapping[str, Any] | None, spec: EmbodimentSpec) -> dict[str, tuple[str, ...]] | None:
    """Check a camera map node ({view: key or [keys]}) against the embodiment's views; None stays None."""
    if node is None:
        return None
    if not isinstance(node, Mapping):
        raise DataError(f"data.cameras must map views to stored camera keys, e.g. {{top: observation.images.cam_high}}, "
                        f"got {node!r}")
    unknown = [view for view in node if view not in spec.camera_names]
    if unknown:
        raise DataError(f"data.cameras names views {unknown} that embodiment {spec.name!r} does not have; "
                        f"its views are: {', '.join(spec.camera_names)}")
    parsed = {}
    for view, keys in node.items():
        keys = [keys] if isinstance(keys, str) else keys
        if not isinstance(keys, Sequence) or not keys or not all(isinstance(k, str) and k for k in keys):
            raise DataError(f"data.cameras.{view} must be a stored camera key or a list of them, got {keys!r}")
        parsed[str(view)] = tuple(keys)
    return parsed


def view_candidates(spec: EmbodimentSpec, camera_map: CameraMap | None, prefix: str = "") -> dict[str, list[str]]:
    """Stored keys that may feed each view, preferred first (the map's keys, else the view's name and aliases)."""
    candidates = {}
    for cam in spec.cameras:
        names = list(camera_map[cam.name]) if camera_map and cam.name in camera_map else [cam.name, *cam.aliases]
        candidates[cam.name] = [key for name in names for key in ([name, prefix + name] if prefix else [name])]
    return candidates


def match_cameras(
    source: str, stored: Sequence[str], spec: EmbodimentSpec, camera_map: CameraMap | None = None, prefix: str = ""
) -> dict[str, str]:
    """{view: stored key} for every view some stored camera feeds; DataError when none does."""
    candidates = view_candidates(spec, camera_map, prefix)
    found = {}
    for view, keys in candidates.items():
        key = next((k for k in keys if k in stored), None)
        if key is not None:
            found[view] = key
    if not found:
        raise DataError(
            f"{source}: none of the stored cameras ({', '.join(stored) or 'none'}) feeds a view of embodiment "
            f"{spec.name!r} (looked for {candidates}); set data.cameras (or the source's `cameras`) to map views to "
            "stored keys, e.g. {top: observation.images.front}"
        )
    missing = [view for view in spec.camera_names if view not in found]
    if missing:
        log.debug("%s: views %s have no stored camera and are black", source, ", ".join(missing))
    return found
