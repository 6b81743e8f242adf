"""How well an IDM reads the frames the policy gives it: held-out real frames, their round trip through the video
model's codec, and the frames the video model imagines from each clip's first frame.

For each held-out clip of the run's target data (the run's `data.val_episodes` last episodes, `--clips` evenly
spread clips each, the run's clip length and frame rate), every IDM (`--idm-run NAME=RUN`; the run's own as
`run`) predicts the action of frames 1..T-1 of each version of the clip, scored by mean L1 against the
recorded actions (real units; each other IDM's imagined L1 is also paired clip by clip against the run's IDM,
with a 95% bootstrap interval):
- real: the rendered frames;
- codec: decode(encode(frame)) through the latent backbone's frozen autoencoder (absent for a pixel backbone);
- imagined: the video model's sample from the clip's first frame and prompt (the policy's sampler: UniPC,
  `--steps` steps, the run's guidance and shift; `--samples` seeds per clip). The imagined future may leave
  the recorded one (the expert's motion is not the only plausible one), so this L1 is an upper bound on the
  decoding error; every IDM reads the same imagined frames, so the IDMs' differences are paired. A video model
  trained with `video.state_conditioning` samples from each clip's first joint state too.
- reimagined S (one per `--reimagine S`): the clip re-imagined by the video model at strength S, as the IDM
  trains on with `idm.train.reimagined` (`VideoPipeline.reimagine`: the clip's latents noised to the time at
  which the sampler's last S share of its steps begins, denoised from its first frame and prompt; one seed per
  clip). A small S keeps the clip's motion, so the recorded actions still describe it.
With `--smooth W` the real and imagined reads are also scored smoothed over W frames, as the policy executes
them with `policy.smooth_frames=W` (each clip's real first frame read in front), paired clip by clip
against the unsmoothed reads.
Every version's PSNR against the real frames is printed once. With `--against NAME=RUN` (a lever's paired
comparison of video models: another run trained on the same data, e.g. with `video.state_conditioning`), each
such run's video model also imagines every clip with the same seeds, and a second table gives every video
model's PSNR and imagined L1 (decoded by `--run`'s IDM), clip by clip paired against `--run`'s: the mean
difference over the clips with a 95% bootstrap interval. With `--nearest N` that table also has a row for recall:
each held-out clip's nearest training clip (by first frame, among N evenly spread starts per training episode),
its recorded frames and actions standing for imagined ones; and every video model is scored against that clip too
(the PSNR of its imagined frames and the L1 of its decoded actions against the nearest clip's), which tells a
model that follows the new scene from one that recalls a demonstration. With `--split train` the video models are
compared on the clips they trained on instead (`--clips` per training episode): a model that reads no better there
than on held-out clips underfits. Nothing here trains; CPU threads are torch's.

Run: python bench/idm_decoding_gap.py --run RUN [--idm-run rt=IDM_RUN ...] [--against state=RUN_S ...]
     [--nearest 40] [--split train] [--reimagine 0.3 ...] [--smooth 3 ...] [--clips 4 --samples 1 --steps 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vidar.data.clips import ClipDataset
from vidar.data.datamodule import VideoDataModule
from vidar.data.sources import target_source
from vidar.policies.frames import smooth_over_frames
from vidar.runs import load_idm, load_video, run_embodiment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cpu_policy import paired  # noqa: E402


def split(run: str, cfg, per_episode: int) -> VideoDataModule:
    """The run's target data, split as it trained: `per_episode` evenly spread clips of each held-out episode."""
    d = cfg.data
    data = VideoDataModule([target_source(d)], num_frames=d.num_frames, fps=d.fps, height=d.height, width=d.width,
                           batch_size=1, val_episodes=d.val_episodes, samples_per_episode=per_episode,
                           embodiment=run_embodiment(run, cfg))
    data.setup()
    return data


def clips(run: str, cfg, per_episode: int, which: str = "val") -> list[dict]:
    """The run's held-out clips (`which` "val"), or its training clips ("train"), at fixed, evenly spread starts
    with their recorded actions."""
    if which == "train":
        items = list(training_clips(run, cfg, per_episode))
    else:
        data = split(run, cfg, per_episode)
        if data.val_set is None:
            raise SystemExit(f"{run} holds out no episodes (data.val_episodes=0): no clips to score on")
        items = [data.val_set[i] for i in range(len(data.val_set))]
    if "actions" not in items[0]:
        raise SystemExit(f"the clips of {run} carry no actions: nothing to score an IDM against")
    return items


def training_clips(run: str, cfg, starts: int) -> ClipDataset:
    """The clips the run's video model trained on, at `starts` evenly spread start frames per training episode."""
    d, train = cfg.data, split(run, cfg, 1).train_sets[0]
    return ClipDataset(train.store.episodes, d.num_frames, d.fps, d.height, d.width, instruction=train.store.instruction,
                       embodiment=train.store.embodiment, samples_per_episode=starts, random_start=False,
                       episode_cache_mb=256)


def nearest_clips(items: list[dict], library) -> list[dict]:
    """For each clip of `items`, the clip of `library` whose first frame is nearest (Euclidean, in pixels): what a
    video model that only recalled its training data would imagine from that first frame."""
    firsts = torch.stack([library[i]["video"][0] for i in range(len(library))]).flatten(1)
    nearest = torch.cdist(torch.stack([item["video"][0] for item in items]).flatten(1), firsts).argmin(1)
    return [library[int(i)] for i in nearest]


def imagine(module, items: list[dict], samples: int, steps: int) -> torch.Tensor:
    """Frames 1..T-1 the video model imagines from every clip's first frame (and state, when it conditions on
    it), `samples` seeds each: [B * samples * (T - 1), 3, H, W], clip by clip."""
    real = torch.stack([item["video"] for item in items])  # [B, T, 3, H, W]
    with torch.no_grad():
        pipeline = module.pipeline(steps=steps, sampler="unipc")
        states = torch.stack([item["qpos"][0] for item in items]) if pipeline.uses_state else None
        imagined = pipeline(real[:, 0], [item["prompt"] for item in items], real.shape[1],
                            seeds=list(range(samples)), states=states)  # [B, K, T, 3, H, W]
    return imagined[:, :, 1:].flatten(0, 2)


def frame_psnr(imagined: torch.Tensor, items: list[dict], samples: int) -> torch.Tensor:
    """Each imagined frame's PSNR (dB, frames in [-1, 1]) against the real frame it stands for, in `imagine`'s
    order."""
    real = torch.stack([item["video"][1:] for item in items]).repeat_interleave(samples, 0).flatten(0, 1)
    error = ((imagined - real) ** 2).flatten(1).mean(1)
    return 10 * torch.log10(4 / error.clamp_min(1e-10))


def reimagine(module, items: list[dict], strength: float, steps: int) -> torch.Tensor:
    """Frames 1..T-1 of every clip re-imagined by the video model at `strength` (seed = the clip's index), as
    `idm.train.reimagined` makes them: [B * (T - 1), 3, H, W]."""
    real = torch.stack([item["video"] for item in items])
    with torch.no_grad():
        pipeline = module.pipeline(steps=steps, sampler="unipc")
        states = {"states": torch.stack([item["qpos"][0] for item in items])} if pipeline.uses_state else {}
        out = pipeline.reimagine(real, [item["prompt"] for item in items], strength, list(range(len(items))), **states)
    return out[:, 1:].flatten(0, 1)


def versions(module, items: list[dict], samples: int, steps: int,
             strengths: tuple[float, ...] = ()) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """Frames 1..T-1 of every clip as [N, 3, H, W] per version (the imagined ones `samples` times as many, clip by
    clip), and each version's mean PSNR against the real frames (the real ones left out)."""
    out = {"real": torch.stack([item["video"][1:] for item in items]).flatten(0, 1)}
    codec = getattr(module.backbone, "codec", None)
    if codec is not None:
        with torch.no_grad():
            out["codec"] = codec.decode(codec.encode(out["real"])).clamp(-1, 1)
    for strength in strengths:
        out[f"reimagined {strength:g}"] = reimagine(module, items, strength, steps)
    out["imagined"] = imagine(module, items, samples, steps)
    psnr = {version: float(frame_psnr(frames, items, samples if version == "imagined" else 1).mean())
            for version, frames in out.items() if version != "real"}
    return out, psnr


def imagined_actions(items: list[dict], samples: int) -> torch.Tensor:
    """The recorded actions of frames 1..T-1, in `imagine`'s order: [B * samples * (T - 1), A]."""
    return torch.stack([item["actions"][1:] for item in items]).float().repeat_interleave(samples, 0).flatten(0, 1)


def smoothed_reads(reads: torch.Tensor, first: torch.Tensor, clips: int, window: int) -> torch.Tensor:
    """An IDM's reads of frames 1..T-1 [clips * (T - 1), A] smoothed over frames as the policy executes them
    (`policy.smooth_frames`): with the read of each clip's real first frame [clips, A] in front, then dropped."""
    sequences = torch.cat([first[:, None], reads.view(clips, -1, reads.shape[-1])], dim=1)
    smooth = np.stack([smooth_over_frames(sequence.numpy(), window) for sequence in sequences])
    return torch.from_numpy(smooth[:, 1:]).flatten(0, 1)


def measure(run: str, idms: dict[str, str], per_episode: int = 4, samples: int = 1, steps: int = 10,
            strengths: tuple[float, ...] = (), windows: tuple[int, ...] = ()
            ) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """({clips, frames, psnr (the imagined frames'), psnr_versions (every version's), sample_s}, IDM name ->
    version -> mean L1 of frames 1..T-1; each IDM but the run's also has `imagined - run`, its imagined L1 minus
    the run's IDM's, clip by clip: (mean, 95% bootstrap low, high)). For each of `windows` the real and the
    imagined reads are also scored smoothed over that many frames (versions `real smoothW`, `imagined smoothW`),
    and every IDM has `imagined smoothW - imagined`, the change smoothing makes, clip by clip."""
    torch.manual_seed(0)
    module, cfg = load_video(run, device="cpu")
    items = clips(run, cfg, per_episode)
    start = time.perf_counter()
    frames, psnr = versions(module, items, samples, steps, tuple(strengths))
    info = {"clips": len(items), "frames": items[0]["video"].shape[0], "psnr": psnr["imagined"],
            "psnr_versions": psnr, "sample_s": time.perf_counter() - start}
    actions = torch.stack([item["actions"] for item in items])[:, 1:].float().flatten(0, 1)  # [B * (T - 1), A]
    targets = {version: imagined_actions(items, samples) if version == "imagined" else actions
               for version in frames}
    table, per_clip = {}, {}
    first = torch.stack([item["video"][0] for item in items])  # the real observation each plan starts from
    for window in windows:
        for version in ("real", "imagined"):
            targets[f"{version} smooth{window}"] = targets[version]
    for name, idm_run in idms.items():
        model, _ = load_idm(idm_run, device="cpu")
        reads = {version: model.predict(batch) for version, batch in frames.items()}
        first_reads = model.predict(first) if windows else None
        for window in windows:
            reads[f"real smooth{window}"] = smoothed_reads(reads["real"], first_reads, len(items), window)
            reads[f"imagined smooth{window}"] = smoothed_reads(
                reads["imagined"], first_reads.repeat_interleave(samples, 0), len(items) * samples, window)
        per_clip[name] = {version: (read - targets[version]).abs().view(len(items), -1).mean(1).numpy()
                          for version, read in reads.items()}
        table[name] = {version: float(errors.mean()) for version, errors in per_clip[name].items()}
    for name in table:
        if name != "run":  # each other IDM against the run's, clip by clip on the same frames
            table[name]["imagined - run"] = paired(per_clip[name]["imagined"], per_clip["run"]["imagined"])
        for window in windows:
            table[name][f"imagined smooth{window} - imagined"] = paired(per_clip[name][f"imagined smooth{window}"],
                                                                        per_clip[name]["imagined"])
    return info, table


def compare_video_models(run: str, against: dict[str, str], per_episode: int = 4, samples: int = 1,
                         steps: int = 10, nearest: int = 0, which: str = "val") -> dict[str, dict[str, float]]:
    """Video model name ("run" and each of `against`) -> mean imagined PSNR and L1 (decoded by `run`'s IDM) over
    `run`'s held-out clips (`which` "val"; "train": its training clips, `per_episode` per training episode), and
    for each of `against` the paired per-clip differences against "run" with their 95% bootstrap intervals
    (`psnr_diff`, `psnr_lo`, `psnr_hi`, `l1_diff`, ...).

    With `nearest` > 0, each held-out clip's nearest training clip (`nearest_clips`, among `nearest` evenly spread
    starts per training episode of `run`) is a row too, "nearest demonstration": its recorded frames as the
    imagined ones, its recorded actions as the decoded ones, paired against "run" like the others. Every video
    model's row then also has `psnr_nearest` and `l1_nearest`: its imagined frames' PSNR against the nearest
    clip's frames, and its decoded actions' L1 against the nearest clip's actions. A model that recalls its
    training data rather than following the new scene is nearer the nearest clip than the real future."""
    if nearest > 0 and which == "train":
        raise SystemExit("--nearest on the training clips would recall each clip itself: score it on the held-out "
                         "clips (--split val)")
    torch.manual_seed(0)
    module, cfg = load_video(run, device="cpu")
    items = clips(run, cfg, per_episode, which)
    idm, _ = load_idm(run, device="cpu")
    targets = imagined_actions(items, samples)
    neighbours = nearest_clips(items, training_clips(run, cfg, nearest)) if nearest > 0 else None
    per_clip = {}
    for name, video_run in {"run": run, **against}.items():
        if name != "run":
            module, other = load_video(video_run, device="cpu")
            shape = [(c.data.num_frames, c.data.fps, c.data.height, c.data.width) for c in (cfg, other)]
            if shape[0] != shape[1]:
                raise SystemExit(f"--against {name}={video_run}: its clips (frames, fps, height, width) {shape[1]} "
                                 f"are not {run}'s {shape[0]}; compare video models trained on the same clips")
        imagined = imagine(module, items, samples, steps)
        reads = idm.predict(imagined)
        per_clip[name] = {"psnr": frame_psnr(imagined, items, samples).view(len(items), -1).mean(1).numpy(),
                          "l1": (reads - targets).abs().view(len(items), -1).mean(1).numpy()}
        if neighbours is not None:
            per_clip[name]["psnr_nearest"] = frame_psnr(imagined, neighbours, samples).view(len(items), -1).mean(1).numpy()
            per_clip[name]["l1_nearest"] = (reads - imagined_actions(neighbours, samples)).abs().view(
                len(items), -1).mean(1).numpy()
    if neighbours is not None:  # the training clip recalled as it was recorded
        recalled = torch.stack([clip["video"][1:] for clip in neighbours]).flatten(0, 1)
        per_clip["nearest demonstration"] = {
            "psnr": frame_psnr(recalled, items, 1).view(len(items), -1).mean(1).numpy(),
            "l1": (imagined_actions(neighbours, 1) - imagined_actions(items, 1)).abs().view(len(items), -1).mean(1).numpy()}
    rows = {}
    for name, scores in per_clip.items():
        row = {key: float(values.mean()) for key, values in scores.items()}
        if name != "run":
            for key in ("psnr", "l1"):
                row[f"{key}_diff"], row[f"{key}_lo"], row[f"{key}_hi"] = paired(scores[key], per_clip["run"][key])
        rows[name] = row
    return rows


def named_runs(entries: list[str], flag: str, taken: dict[str, str], holding: str) -> dict[str, str]:
    """`taken` and NAME -> RUN of each NAME=RUN entry of `flag`; a NAME already used ("run" included) is refused."""
    runs = dict(taken)
    for entry in entries:
        name, _, run = entry.partition("=")
        if not (name and run) or name in runs or name == "run":
            raise SystemExit(f"{flag} {entry!r}: give NAME=RUN with a new NAME (not 'run'), RUN a run with {holding}")
        runs[name] = run
    return runs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="the run with the video model, its codec and its data")
    parser.add_argument("--idm-run", action="append", default=[], help="NAME=RUN: another run's IDM, scored too")
    parser.add_argument("--clips", type=int, default=4, help="evenly spread clips per held-out episode")
    parser.add_argument("--samples", type=int, default=1, help="imagined samples (seeds) per clip")
    parser.add_argument("--steps", type=int, default=10, help="UniPC sampling steps (the recipe's policy: 10)")
    parser.add_argument("--against", action="append", default=[],
                        help="NAME=RUN: another run's video model, imagining the same clips, paired against --run's")
    parser.add_argument("--smooth", action="append", type=int, default=[],
                        help="W: also score the reads smoothed over W frames, as policy.smooth_frames=W executes them")
    parser.add_argument("--reimagine", action="append", type=float, default=[],
                        help="S: also score the clips re-imagined at strength S (idm.train.reimagined.strength)")
    parser.add_argument("--nearest", type=int, default=0, metavar="N",
                        help="also score each held-out clip's nearest training clip (of N evenly spread starts per "
                             "training episode) as a video model that recalls its data, and every model against it")
    parser.add_argument("--split", choices=("val", "train"), default="val",
                        help="the clips the video models are compared on: held out (val) or trained on (train; "
                             "--clips per training episode), which tells underfitting from a failure to generalise")
    args = parser.parse_args(argv)
    against = named_runs(args.against, "--against", {}, "a video/ stage trained on the same data")
    idms = named_runs(args.idm_run, "--idm-run", {"run": args.run}, "an idm/ stage")
    windows = tuple(args.smooth)
    info, table = measure(args.run, idms, args.clips, args.samples, args.steps, tuple(args.reimagine), windows)
    print(f"{info['clips']} held-out clips of {info['frames']} frames, {args.samples} imagined sample(s) each: "
          f"imagined PSNR {info['psnr']:.2f} dB ({info['sample_s']:.0f} s to sample)")
    print("PSNR against the real frames: " + ", ".join(f"{v} {p:.2f} dB" for v, p in info["psnr_versions"].items()))
    versions_ = [v for v in table["run"] if not v.endswith(" - imagined")]
    others = len(table) > 1
    print("| IDM | " + " | ".join(f"L1 {v}" for v in versions_) + (" | L1 imagined - run (95% CI) |" if others else " |"))
    print("|---|" + "---|" * (len(versions_) + others))
    for name, cells in table.items():
        paired_cell = ""
        if others:
            diff = cells.get("imagined - run")
            paired_cell = " | -" if diff is None else " | {:+.4f} ({:+.4f}, {:+.4f})".format(*diff)
        print(f"| {name} ({idms[name]}) | " + " | ".join(f"{cells[v]:.4f}" for v in versions_) + paired_cell + " |")
    for window in windows:
        print(f"smoothing over {window} frames, imagined L1 change clip by clip (95% CI): " + ", ".join(
            "{} {:+.4f} ({:+.4f}, {:+.4f})".format(name, *cells[f"imagined smooth{window} - imagined"])
            for name, cells in table.items()))
    if against or args.nearest or args.split == "train":
        rows = compare_video_models(args.run, against, args.clips, args.samples, args.steps, args.nearest, args.split)
        print(f"\nvideo models on the same {'training' if args.split == 'train' else 'held-out'} clips and seeds, imagined frames decoded by {args.run}'s IDM, paired "
              "per clip against run (95% bootstrap interval)" + (
                  f"; nearest demonstration: the training clip (of {args.nearest} starts per training episode) whose "
                  "first frame is nearest, its recorded frames and actions; PSNR / L1 to nearest: a model's imagined "
                  "frames and decoded actions against that clip's" if args.nearest else "") + ":")
        extra = ["PSNR to nearest dB", "L1 to nearest"] if args.nearest else []
        print("| video model | PSNR dB | L1 imagined | PSNR - run | L1 - run | " + "".join(f"{e} | " for e in extra))
        print("|---|---|---|---|---|" + "---|" * len(extra))
        sources = {"run": args.run, **against, "nearest demonstration": "recorded"}
        for name, row in rows.items():
            cells = [f"{row['psnr']:.2f}", f"{row['l1']:.4f}"]
            if name != "run":
                cells += [f"{row['psnr_diff']:+.2f} ({row['psnr_lo']:+.2f}, {row['psnr_hi']:+.2f})",
                          f"{row['l1_diff']:+.4f} ({row['l1_lo']:+.4f}, {row['l1_hi']:+.4f})"]
            else:
                cells += ["-", "-"]
            if args.nearest:
                cells += [f"{row['psnr_nearest']:.2f}", f"{row['l1_nearest']:.4f}"] if "l1_nearest" in row else ["-", "-"]
            print(f"| {name} ({sources[name]}) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
