"""What the selective scan (the token loop) costs here, forward and forward + backward.

    .venv/bin/python benchmarks/scan.py --threads 1 --out bench_out/scan.md

Shapes of one FastDP Mamba block (d_inner 256, d_state 16), sequences of 8 and 32 tokens, batch 1
(sampling) and 128 (training), forward under torch.inference_mode and forward + backward.
Median CPU time per call of --reps (batch 1) / --reps-large (batch 128) calls, in brackets.
(The closed-form "segsum" scan was 7-100x slower at these lengths and is gone: docs/policy.md.)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from fastdp.policy.scan import SCAN_METHODS, selective_scan_tokens


def inputs(batch: int, length: int, d_inner: int = 256, d_state: int = 16) -> dict:
    g = torch.Generator().manual_seed(0)
    return dict(
        u=torch.randn(batch, length, d_inner, generator=g),
        delta=torch.randn(batch, length, d_inner, generator=g) - 3,
        A=-torch.exp(torch.rand(d_inner, d_state, generator=g) * 2),
        B=torch.randn(batch, length, d_state, generator=g),
        C=torch.randn(batch, length, d_state, generator=g),
        D=torch.ones(d_inner),
        z=torch.randn(batch, length, d_inner, generator=g),
    )


def time_ms(fn, calls: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(calls):
        start = time.process_time()
        fn()
        times.append((time.process_time() - start) * 1e3)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reps", type=int, default=100, help="calls per batch-1 case")
    parser.add_argument("--reps-large", type=int, default=5, help="calls per batch-128 case")
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = ["| tokens | batch | pass | " + " | ".join(f"{m} ms" for m in SCAN_METHODS) + " |"]
    rows.append("|---|---|---|" + "---|" * len(SCAN_METHODS))
    for length in (8, 32):
        for batch in (1, 128):
            x = inputs(batch, length)
            for backward in (False, True):
                cells = []
                for method in SCAN_METHODS:
                    calls = args.reps if batch == 1 else args.reps_large

                    def call(method=method, backward=backward, x=x):
                        if not backward:
                            with torch.inference_mode():
                                selective_scan_tokens(**x, delta_softplus=True, method=method)
                            return
                        leaves = {k: v.detach().requires_grad_() for k, v in x.items()}
                        out = selective_scan_tokens(**leaves, delta_softplus=True, method=method)
                        F.mse_loss(out, torch.zeros_like(out)).backward()

                    cells.append(f"{time_ms(call, calls):.2f} ({calls})")
                pass_name = "fwd+bwd" if backward else "fwd"
                rows.append(f"| {length} | {batch} | {pass_name} | " + " | ".join(cells) + " |")
                print(rows[-1], flush=True)
    table = f"Selective scan, CPU time per call (calls), {args.threads} thread(s)\n\n"
    table += "\n".join(rows) + "\n"
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)


if __name__ == "__main__":
    main()
