"""Episodes (ACT HDF5 and LeRobot formats), the unified observation space, clip datasets, mixtures, datamodules.

The datamodules import Lightning, so they load on first use (`vidar.data.VideoDataModule`).
"""

from typing import Any

from vidar.data.clips import ClipDataset, FrameDataset, clip_frame_indices, clip_span, max_clip_start
from vidar.data.episode import Episode
from vidar.data.episode_ref import EpisodeRef
from vidar.data.formats import detect_format, open_episodes
from vidar.data.hdf5 import list_episodes, read_episode, read_episode_meta, write_episode
from vidar.data.mixture import dataset_probabilities, mixture_sampler
from vidar.data.observation import aggregate, build_prompt, layout, resize, to_model_range, unified_frame
from vidar.data.synthetic import ensure_synthetic_dataset, make_synthetic_episode, render_views, synthetic_trajectory
from vidar.embodiment import ALOHA, CameraSpec, EmbodimentSpec, get_embodiment

__all__ = [
    "ALOHA",
    "CameraSpec",
    "ClipDataset",
    "EmbodimentSpec",
    "Episode",
    "EpisodeRef",
    "FrameDataModule",
    "FrameDataset",
    "VideoDataModule",
    "aggregate",
    "build_prompt",
    "clip_frame_indices",
    "clip_span",
    "dataset_probabilities",
    "detect_format",
    "ensure_synthetic_dataset",
    "get_embodiment",
    "layout",
    "list_episodes",
    "make_synthetic_episode",
    "max_clip_start",
    "mixture_sampler",
    "open_episodes",
    "parse_sources",
    "read_episode",
    "read_episode_meta",
    "render_views",
    "resize",
    "split_episodes",
    "synthetic_trajectory",
    "to_model_range",
    "unified_frame",
    "write_episode",
]

_LAZY = {"FrameDataModule", "VideoDataModule", "parse_sources", "split_episodes"}


def __getattr__(name: str) -> Any:
    """Load the Lightning datamodules only when asked for."""
    if name in _LAZY:
        from vidar.data import datamodule

        return getattr(datamodule, name)
    raise AttributeError(f"module 'vidar.data' has no attribute {name!r}")
