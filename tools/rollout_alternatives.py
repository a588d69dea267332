"""Paired timings of alternative ways to run the predictor's 64 x 12 rollout on this CPU.

    python tools/rollout_alternatives.py --checkpoint c3jepa_ros/checkpoints/predictor \
        --json out/results/rollout_alternatives.json [--compile]

A diagnostic for docs/PREDICTOR.md ("Fused decode kernels"): each variant is called
alternately with the KV-cached rollout on the plain PyTorch ops (``plain``, the same code
with ``decode_kernels.disabled()``) on the same inputs, so the VM's drift cancels in the
paired ratio. Variants:

- ``fused``: the shipped default on an AVX-512 CPU, the fused decode kernels;
- ``sdpa``: the plain decode with its attention through ``F.scaled_dot_product_attention``
  instead of the two batched products and the unnormalised softmax (the FLOP counter reports
  0 FLOPs for the CPU flash kernel);
- ``split_threads``: two Python threads, each rolling out half the candidates on the plain
  ops with one intra-op torch thread (the GIL is released inside each ATen op);
- ``compile`` (with ``--compile``; minutes on 2 cores): ``torch.compile`` of the plain
  KV-cached window (inductor, static shapes).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from c3jepa_ros.eval.bench_predictor import count_flops, matmul_rate
from c3jepa_ros.model import decode_kernels
from c3jepa_ros.model.predictor import AdaLNBlock, ControlPredictor, load_predictor


def decode_sdpa(self: AdaLNBlock, x, mod, k_t, v, pos: int, stable: bool = False):
    """``AdaLNBlock.decode`` with SDPA attention over the same caches (keys stored transposed,
    [M*h, dh, L], as ``_decode_window`` fills the history prefix; SDPA reads a transposed view)."""
    M, K, W = x.shape
    nh, dh = self.heads, W // self.heads
    end = pos + K
    sh1, sc1, g1, sh2, sc2, g2 = mod.chunk(6, dim=-1)  # 6 x [M, 1, W]
    h = torch.addcmul(sh1, F.layer_norm(x, (W,), eps=self.norm1.eps), sc1)
    q, k, val = F.linear(h, self.qkv.weight, self.qkv.bias).view(M, K, 3, nh, dh).unbind(2)  # 3 x [M, K, h, dh]
    k_t.view(M, nh, dh, -1)[..., pos:end] = k.permute(0, 2, 3, 1)  # [M, h, dh, K]
    v.view(M, nh, -1, dh)[:, :, pos:end] = val.transpose(1, 2)  # [M, h, K, dh]
    keys = k_t.view(M, nh, dh, -1)[..., :end].transpose(-1, -2)  # [M, h, end, dh], a view
    a = F.scaled_dot_product_attention(q.transpose(1, 2), keys, v.view(M, nh, -1, dh)[:, :, :end])  # [M, h, K, dh]
    x = torch.addcmul(x, g1, F.linear(a.transpose(1, 2).reshape(M, K, W), self.proj.weight, self.proj.bias))
    h = torch.addcmul(sh2, F.layer_norm(x, (W,), eps=self.norm2.eps), sc2)
    fc1, fc2 = self.mlp[0], self.mlp[2]
    return torch.addcmul(x, g2, F.linear(F.gelu(F.linear(h, fc1.weight, fc1.bias)), fc2.weight, fc2.bias))


def paired(base, variant, pairs: int) -> tuple[list[float], list[float]]:
    """Alternate the two calls (two warm-up pairs first) -> their wall times in seconds."""
    tb, tv = [], []
    for i in range(pairs + 2):
        for fn, out in ((base, tb), (variant, tv)):
            t0 = time.perf_counter()
            fn()
            if i >= 2:
                out.append(time.perf_counter() - t0)
    return tb, tv


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="", help="predictor stem (default: a fresh Table I model)")
    ap.add_argument("--json", required=True)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (minutes on 2 cores)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = (load_predictor(args.checkpoint) if args.checkpoint else ControlPredictor()).eval()
    c = model.config
    g = torch.Generator().manual_seed(0)
    hist = torch.randn(1, c.history, c.n_tokens, c.token_dim, generator=g)  # [1, H, K, D]
    hist_ctrl = torch.rand(1, c.history, c.ctrl_dim, generator=g) * 2 - 1  # [1, H, C]
    fut = torch.rand(1, args.candidates, c.future, c.ctrl_dim, generator=g) * 2 - 1  # [1, N, F, C]
    half = args.candidates // 2

    def plain():
        with decode_kernels.disabled():
            return model.rollout(hist, hist_ctrl, fut)

    def fused():
        return model.rollout(hist, hist_ctrl, fut)

    def sdpa():
        orig, AdaLNBlock.decode = AdaLNBlock.decode, decode_sdpa
        try:
            return plain()
        finally:
            AdaLNBlock.decode = orig

    def split_threads():
        outs: list = [None, None]

        def work(i: int) -> None:
            with torch.inference_mode(), decode_kernels.disabled():
                outs[i] = model.rollout(hist, hist_ctrl, fut[:, i * half:(i + 1) * half])

        torch.set_num_threads(1)
        workers = [threading.Thread(target=work, args=(i,)) for i in range(2)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        torch.set_num_threads(args.threads)
        return torch.cat(outs, dim=1)

    variants = {"sdpa": sdpa, "split_threads": split_threads}
    if decode_kernels.load():
        variants = {"fused": fused, **variants}
    res: dict = {"threads": args.threads, "candidates": args.candidates, "steps": c.future, "pairs": args.pairs,
                 "model_id": model.model_id, "matmul_fp32_gflops": matmul_rate(torch.device("cpu")) / 1e9}
    with torch.inference_mode():
        ref = plain()
        res["gflop"] = count_flops(plain) / 1e9
        res["decode_kernels"] = decode_kernels.status()
        if args.compile:
            window = model._decode_window
            compiled = torch.compile(window, dynamic=False)
            t0 = time.perf_counter()
            model._decode_window = compiled
            plain()
            res["compile_s"] = time.perf_counter() - t0
            model._decode_window = window

            def compiled_rollout():
                model._decode_window = compiled
                try:
                    return plain()
                finally:
                    model._decode_window = window

            variants["compile"] = compiled_rollout
        rows = {}
        for name, fn in variants.items():
            diff = float((fn() - ref).abs().max())
            tb, tv = paired(plain, fn, args.pairs)
            rows[name] = {"plain_median_ms": 1e3 * float(np.median(tb)),
                          "variant_median_ms": 1e3 * float(np.median(tv)),
                          "median_paired_ratio": float(np.median(np.array(tv) / np.array(tb))),
                          "max_abs_diff": diff}
            print(f"{name}: {rows[name]['variant_median_ms']:.1f} ms against plain {rows[name]['plain_median_ms']:.1f} "
                  f"ms (paired ratio {rows[name]['median_paired_ratio']:.2f}, max |diff| {diff:.1e})")
        res["variants"] = rows
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
