"""Which stored camera feeds each of an embodiment's views, in any episode format.

A camera map is {view: stored key, [keys] or {key, role}}: the first key present in an episode feeds the
view (a key the map names that the episode lacks is an error), and `role` is the view's text in the prompt.
Without one, a view is fed by the stored camera named like it or like one of its aliases (ALOHA's `top` by
`cam_high` or `top`); a format whose keys carry a prefix (LeRobot's `observation.images.`) passes it, so
`observation.images.cam_high` feeds `top` too. Views nothing feeds are black.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from vidar.embodiment import EmbodimentSpec
from vidar.errors import DataError

log = logging.getLogger(__name__)

CameraMap = Mapping[str, Sequence[str]]


def parse_camera_map(node: Mapping[str, Any] | None, spec: EmbodimentSpec) -> dict[str, tuple[str, ...]] | None:
    """Check a camera map node against the embodiment's views: {view: stored keys}; None stays None.

    A view's value is a stored key, a list of keys (the first present feeds it), or a mapping with `key` /
    `keys` and `role` (the view's text in the prompt, see `camera_roles`); a mapping with only a role keeps
    the view's default keys.
    """
    if node is None:
        return None
    _check_views(node, spec)
    parsed = {}
    for view, value in node.items():
        keys = value.get("keys", value.get("key")) if isinstance(value, Mapping) else value
        if keys is None and isinstance(value, Mapping):
            continue
        keys = [keys] if isinstance(keys, str) else keys
        if not isinstance(keys, Sequence) or not keys or not all(isinstance(k, str) and k for k in keys):
            raise DataError(f"data.cameras.{view} must be a stored camera key, a list of them, or "
                            f"{{key: KEY, role: TEXT}}, got {value!r}")
        parsed[str(view)] = tuple(keys)
    return parsed or None


def camera_roles(node: Mapping[str, Any] | None, spec: EmbodimentSpec) -> dict[str, str]:
    """The prompt roles a camera map gives ({view: {role: "a fixed high camera"}}), by view."""
    if node is None:
        return {}
    _check_views(node, spec)
    roles = {}
    for view, value in node.items():
        if isinstance(value, Mapping) and value.get("role") is not None:
            if not isinstance(value["role"], str) or not value["role"].strip():
                raise DataError(f"data.cameras.{view}.role must be a text such as 'a fixed high camera', "
                                f"got {value['role']!r}")
            roles[str(view)] = value["role"]
    return roles


def _check_views(node: Any, spec: EmbodimentSpec) -> None:
    if not isinstance(node, Mapping):
        raise DataError(f"data.cameras must map views to stored camera keys, e.g. {{top: observation.images.cam_high}}, "
                        f"got {node!r}")
    unknown = [view for view in node if view not in spec.camera_names]
    if unknown:
        raise DataError(f"data.cameras names views {unknown} that embodiment {spec.name!r} does not have; "
                        f"its views are: {', '.join(spec.camera_names)}")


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
    """{view: stored key} for every view some stored camera feeds; DataError when none does, or when a view the
    map names explicitly finds none of its keys (a typo must not leave a view silently black)."""
    candidates = view_candidates(spec, camera_map, prefix)
    found = {}
    for view, keys in candidates.items():
        key = next((k for k in keys if k in stored), None)
        if key is not None:
            found[view] = key
        elif camera_map and view in camera_map:
            raise DataError(
                f"{source}: data.cameras.{view} names {list(camera_map[view])}, which the episode does not store; "
                f"its cameras are: {', '.join(stored) or 'none'}"
            )
    if not found:
        raise DataError(
            f"{source}: none of the stored cameras ({', '.join(stored) or 'none'}) feeds a view of embodiment "
            f"{spec.name!r} (looked for {candidates}); set data.cameras (or the source's `cameras`) to map views to "
            "stored keys, e.g. {top: observation.images.front}, or set the source's `embodiment: auto` to take the "
            "robot and its cameras from the data"
        )
    missing = [view for view in spec.camera_names if view not in found]
    if missing:
        log.debug("%s: views %s have no stored camera and are black", source, ", ".join(missing))
    return found
