"""Which bfloat16 CPU convolutions this torch computes wrong: the reason for `predict`'s float32 recompute.

For each stride, input channels and batch size, tries 3x3 convolutions (padding 1, channels-last,
fresh random weights each try) on every input of 1-12 rows by 1-5 columns, and prints the sizes
whose bf16 output is not finite or is off by more than 5% of its scale against the same bf16 inputs
convolved in float32 with oneDNN switched off. On torch 2.14.1 the stride-2 sizes with a 1-pixel-wide
output fail, from 3 or 9 rows up depending on the channels; `InverseDynamics.predict` redoes such
layers in float32.
Once this prints no failing size, the hook in vidar/idm/base.py can go.

Run: python bench/check_bf16_conv.py [--tries 4]
"""

from __future__ import annotations

import argparse
import warnings

import torch
import torch.nn.functional as F


def fails(batch: int, channels: int, rows: int, cols: int, stride: int, tries: int) -> bool:
    """Whether any of `tries` bf16 convolutions of this shape comes out non-finite or wrong."""
    for _ in range(tries):
        weight = torch.randn(2 * channels, channels, 3, 3) * channels**-0.5
        x = torch.randn(batch, channels, rows, cols).contiguous(memory_format=torch.channels_last).bfloat16()
        with torch.no_grad():
            with torch.backends.mkldnn.flags(enabled=False):
                ref = F.conv2d(x.float(), weight.bfloat16().float(), None, stride, 1)
            out = F.conv2d(x, weight.bfloat16(), None, stride, 1).float()
        if not torch.isfinite(out).all() or (out - ref).abs().max() > 0.05 * ref.abs().max():
            return True
    return False


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=4, help="random convolutions per shape")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="TF32 acceleration")
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} threads")
    print("| stride | in channels | batch | failing input sizes (rows x cols) |\n|---|---|---|---|")
    for stride in (1, 2):
        for channels in (64, 256):
            for batch in (1, 4):
                bad = [f"{r}x{c}" for c in range(1, 6) for r in range(1, 13)
                       if fails(batch, channels, r, c, stride, args.tries)]
                print(f"| {stride} | {channels} | {batch} | {', '.join(bad) or 'none'} |", flush=True)


if __name__ == "__main__":
    main()
