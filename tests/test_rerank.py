"""Rerankers: the contract, the builder, and each built-in on crafted videos whose right answer is known."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from vidar import builders
from vidar.embodiment import ALOHA
from vidar.errors import ConfigError
from vidar.rerank import Candidates, Ranking, best_index
from vidar.rerank.action import ActionReranker
from vidar.rerank.consensus import ConsensusReranker
from vidar.rerank.heuristic import HeuristicReranker

T, H, W = 8, 36, 32  # 36x32 fits ALOHA's unified layout: top 24x32, wrists 12x16 each


SPEEDS = (0, 1, 2, 3, 3, 2, 1, 0)  # pixels per frame: the arm speeds up and slows down


def moving_square(t: int = T, offset: int = 0, scale: int = 1) -> torch.Tensor:
    """A grey scene with a white square sliding right in the top view; the wrist views change as fast as it moves."""
    video = torch.full((t, 3, H, W), -0.5)
    x, light = 2 + offset, -0.5
    for i in range(t):
        x += scale * SPEEDS[i]
        light += 0.05 * scale * SPEEDS[i]  # both wrist cameras change with the arm's motion
        video[i, :, 6:14, x:x + 8] = 1.0
        video[i, :, 24:, :] = light
    return video


def candidates(*videos: torch.Tensor, decode=None) -> Candidates:
    stacked = torch.stack(videos)
    return Candidates(stacked, stacked[0, 0].clone(), "move the square", fps=10.0, embodiment=ALOHA, decode=decode)


def test_ties_go_to_the_lowest_index_and_rankings_keep_their_terms():
    assert best_index(torch.tensor([0.5, 2.0, 2.0])) == 1
    ranking = Ranking.from_terms({"a": torch.tensor([1.0, 2.0]), "b": torch.tensor([0.0, -3.0])}, {"a": 1.0, "b": 0.5})
    assert torch.allclose(ranking.scores, torch.tensor([1.0, 0.5])) and ranking.best == 0
    assert ranking.details[1] == {"a": 2.0, "b": -3.0, "score": 0.5}


def test_builder_makes_every_shipped_reranker_from_its_config(compose_config):
    for name, cls in (("heuristic", HeuristicReranker), ("action", ActionReranker), ("consensus", ConsensusReranker)):
        assert isinstance(builders.build_reranker(compose_config(f"reranker={name}").reranker), cls)
    none = builders.build_reranker(compose_config("reranker=none").reranker)
    assert none.max_candidates == 1
    with pytest.raises(ConfigError, match="has no terms \\['colour'\\]"):
        HeuristicReranker(weights={"colour": 1.0})


def test_heuristic_rejects_a_block_that_appears_abruptly():
    smooth = moving_square()
    popping = smooth.clone()
    popping[4:, :, 2:8, 20:28] = 1.0  # a colour block appears from nowhere at frame 4
    ranking = HeuristicReranker().rank(candidates(popping, smooth, smooth))
    assert ranking.best == 1  # the tie between 1 and 2 goes to the lowest index
    assert ranking.details[0]["abrupt"] < ranking.details[1]["abrupt"]


def test_heuristic_prefers_a_first_frame_that_agrees_with_the_observation():
    good = moving_square()
    jumped = moving_square(offset=10)
    jumped[0] = good[0]  # the conditioning frame is the observation; the next one jumps elsewhere
    ranking = HeuristicReranker().rank(candidates(jumped, good))
    assert ranking.best == 1 and ranking.details[0]["first_frame"] < ranking.details[1]["first_frame"]


def test_heuristic_prefers_views_that_move_together_and_smooth_motion():
    good = moving_square()
    still_wrists = good.clone()
    still_wrists[:, :, 24:, :] = torch.randn(T, 3, 12, W) * 0.3  # wrist views flicker unrelated to the arm
    ranking = HeuristicReranker(weights={"abrupt": 0, "first_frame": 0, "views": 1, "smooth": 0}).rank(
        candidates(still_wrists, good))
    assert ranking.best == 1
    jerky = moving_square()
    jerky[1::2] = moving_square(offset=4)[1::2]  # the square shakes back and forth along its way
    ranking = HeuristicReranker(weights={"abrupt": 0, "first_frame": 0, "views": 0, "smooth": 1}).rank(
        candidates(jerky, good))
    assert ranking.best == 1


def decode_from_brightness(video: torch.Tensor) -> torch.Tensor:
    """A stand-in IDM: every joint follows the frame's mean brightness; the counter proves one decode per video."""
    decode_from_brightness.calls += 1
    level = video.mean(dim=(1, 2, 3))
    return level[:, None].expand(-1, 14).clone()


def test_action_reranker_prefers_a_smooth_trajectory_within_the_limits_and_decodes_once():
    decode_from_brightness.calls = 0
    ramp = torch.linspace(-0.5, 0.5, T)[:, None, None, None].expand(T, 3, H, W).clone()
    zigzag = ramp.clone()
    zigzag[1::2] += 0.4
    beyond = ramp + 2.0  # decodes to grippers above 1 (open beyond their range)
    cands = candidates(zigzag, beyond, ramp, decode=decode_from_brightness)
    ranking = ActionReranker().rank(cands)
    assert ranking.best == 2
    assert ranking.details[0]["jerk"] < ranking.details[2]["jerk"] and ranking.details[1]["limits"] < 0
    assert cands.actions().shape == (3, T, 14) and decode_from_brightness.calls == 3


def test_action_reranker_without_an_idm_says_what_it_needs():
    with pytest.raises(ConfigError, match="no inverse dynamics model"):
        ActionReranker().rank(candidates(moving_square(), moving_square()))


def test_consensus_keeps_the_trajectory_the_others_agree_with_and_decodes_once():
    decode_from_brightness.calls = 0
    ramp = torch.linspace(-0.5, 0.5, T)[:, None, None, None].expand(T, 3, H, W).clone()
    outlier = ramp + 0.8  # a future only this sample imagines
    cands = candidates(outlier, ramp + 0.1, ramp - 0.1, ramp, ramp - 0.05, decode=decode_from_brightness)
    ranking = ConsensusReranker().rank(cands)
    assert ranking.best == 3  # the middle of the four that agree: neither the first one nor the outlier
    agreement = [d["agreement"] for d in ranking.details]
    assert agreement[0] == min(agreement) and all(a <= 0 for a in agreement)
    assert decode_from_brightness.calls == 5 and cands.actions().shape == (5, T, 14)
    twins = ConsensusReranker().rank(candidates(ramp, ramp + 0.3, decode=decode_from_brightness))
    assert twins.scores[0] == twins.scores[1] and twins.best == 0  # K = 2: a tie, the first wins


def test_consensus_without_joint_limits_or_an_idm_says_what_it_needs():
    with pytest.raises(ConfigError, match="no inverse dynamics model"):
        ConsensusReranker().rank(candidates(moving_square(), moving_square()))
    bare = candidates(moving_square(), moving_square(), decode=decode_from_brightness)
    bare.embodiment = dataclasses.replace(ALOHA, action_low=(), action_high=())
    with pytest.raises(ConfigError, match="reranker 'consensus' needs the joint limits"):
        ConsensusReranker().rank(bare)


def test_aloha_limits_match_the_simulator():
    from vidar.sim.env import AlohaSim

    sim = AlohaSim("transfer_cube")
    low, high = ALOHA.action_limits
    assert torch.allclose(torch.tensor(low), torch.tensor(sim.action_low, dtype=torch.float32), atol=1e-4)
    assert torch.allclose(torch.tensor(high), torch.tensor(sim.action_high, dtype=torch.float32), atol=1e-4)


def tiny_clip_folder(folder):
    """A random-initialised CLIPModel with a character-level CLIP tokenizer, saved the way a real one is."""
    import json

    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    chars = list("abcdefghijklmnopqrstuvwxyz0123456789.,'!?-")
    vocab = {token: i for i, token in enumerate([*chars, *(c + "</w>" for c in chars), "<|startoftext|>",
                                                 "<|endoftext|>"])}
    folder.mkdir()
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt")).save_pretrained(folder)
    config = CLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=64, bos_token_id=len(vocab) - 2,
                         eos_token_id=len(vocab) - 1),
        vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        projection_dim=8)
    torch.manual_seed(0)
    CLIPModel(config).save_pretrained(folder)
    return folder


def test_clip_reranker_scores_the_mean_frame_text_similarity_from_a_local_folder(tmp_path, compose_config):
    from transformers import AutoTokenizer, CLIPModel

    from vidar.rerank.clip import CLIP_MEAN, CLIP_STD, ClipReranker

    folder = tiny_clip_folder(tmp_path / "clip")
    reranker = builders.build_reranker(compose_config("reranker=clip", f"reranker.pretrained={folder}").reranker)
    assert isinstance(reranker, ClipReranker)
    a, b = moving_square(), moving_square(offset=8)
    ranking = reranker.rank(candidates(a, b, a))
    assert ranking.scores[0] == ranking.scores[2] and ranking.best in (0, 1)
    # the same number by hand: frames 1..7 sampled uniformly (6 of them), resized to 32x32, CLIP-normalised
    model, tokenizer = CLIPModel.from_pretrained(folder).eval(), AutoTokenizer.from_pretrained(folder)
    index = torch.linspace(1, T - 1, 6).round().long()
    images = torch.nn.functional.interpolate((b[index] + 1) / 2, size=(32, 32), mode="bilinear", antialias=True)
    images = (images - torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        image = model.get_image_features(pixel_values=images).pooler_output
        text = model.get_text_features(**tokenizer(["move the square"], return_tensors="pt")).pooler_output
    expected = torch.nn.functional.cosine_similarity(image, text).mean()
    assert torch.isclose(ranking.scores[1], expected, atol=1e-5)
    with pytest.raises(ConfigError, match="needs reranker.pretrained=DIR"):
        ClipReranker()
    with pytest.raises(ConfigError, match="has no config.json"):
        ClipReranker(pretrained=str(tmp_path))


class Miscounting(HeuristicReranker):
    """A reranker that returns one score too many (or a NaN), as a broken plugin would."""

    extra, nan = 1, False

    def rank(self, candidates):
        k = len(candidates) + self.extra
        scores = torch.zeros(k)
        if self.nan:
            scores[0] = float("nan")
        return Ranking(scores, [{}] * k)


@pytest.mark.parametrize("extra, nan, phrase", [(1, False, r"scores of shape \(4,\) for 3 candidates"),
                                                (-1, False, r"scores of shape \(2,\) for 3 candidates"),
                                                (0, True, "NaN or infinite scores")])
def test_a_reranker_breaking_its_contract_is_named_with_its_distribution(extra, nan, phrase):
    from vidar.errors import PluginError
    from vidar.registry import get_entry
    from vidar.rerank.base import checked_ranking

    broken = Miscounting()
    broken.extra, broken.nan = extra, nan
    broken.plugin_entry = get_entry("reranker", "heuristic")
    videos = torch.zeros(3, 4, 3, 12, 16)
    with pytest.raises(PluginError, match=f"reranker 'heuristic' from distribution 'vidar': rank\\(\\) returned {phrase}"):
        checked_ranking(broken, Candidates(videos, videos[0, 0], "x"))
    from omegaconf import OmegaConf

    built = builders.build_reranker(OmegaConf.create({"name": "heuristic"}))  # the builder records the entry
    assert built.plugin_entry.name == "heuristic" and built.plugin_entry.distribution == "vidar"
