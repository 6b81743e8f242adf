"""bench/idm_decoding_gap.py's recall baseline on crafted clips (the run-based path: tests/test_progress.py)."""

from __future__ import annotations

import torch

from conftest import load_bench


def clip(first: float, rest: float) -> dict:
    """A 3-frame clip whose first frame is all `first` and whose later frames are all `rest`."""
    video = torch.full((3, 3, 4, 4), rest)
    video[0] = first
    return {"video": video}


def test_each_clip_recalls_the_library_clip_with_the_nearest_first_frame_whatever_follows_it():
    bench = load_bench("idm_decoding_gap")
    library = [clip(-0.5, 0.9), clip(0.1, -0.9), clip(0.6, 0.0)]
    items = [clip(0.2, 0.9), clip(-0.4, 0.0), clip(0.5, -0.9), clip(0.4, 0.5)]  # the last: nearer 0.6 than 0.1
    recalled = bench.nearest_clips(items, library)
    assert [r is library[i] for r, i in zip(recalled, (1, 0, 2, 2))] == [True] * 4
    # the later frames play no part: a library clip whose later frames match the item's is not preferred
    assert bench.nearest_clips([clip(0.12, 0.0)], [clip(0.1, 0.9), clip(0.6, 0.0)])[0]["video"][1, 0, 0, 0] == 0.9
