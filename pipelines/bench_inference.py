"""Inference cost of base, rkf (unfused N branches), rkf after deploy() and MOFA, side by side.

    python pipelines/bench_inference.py [--sizes 640x360 1600x1200] [--repeats 10] [--threads 2]

Runs interleaved (one of each model per round, after a warm-up) and reports the median time per
image, the ratio to base, and peak memory: on CUDA the allocator's peak, on CPU the growth of
the maximum resident set size of a fresh process that runs one extraction of that model alone.
Also prints parameters and convolution FLOPs per megapixel.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time

import torch

from drkf_sfm.models import MOFA, build_model, set_explicit


def conv_flops_per_mp(model: torch.nn.Module, size=(512, 512)) -> float:
    """Multiply-adds x 2 of all convolutions for one megapixel (counted with forward hooks)."""
    flops = 0

    def hook(mod, inp, out):
        nonlocal flops
        k = mod.weight.shape[1] * mod.weight.shape[2] * mod.weight.shape[3]
        flops += 2 * k * out.numel()

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        model.dense(torch.rand(1, 1, *size))
    for h in hooks:
        h.remove()
    return flops / (size[0] * size[1] / 1e6)


def make_models() -> dict:
    base = build_model("base").eval()
    rkf = set_explicit(build_model("rkf"), True).eval()
    return {"base": base, "rkf (unfused, N=4 branches)": rkf, "rkf deployed": rkf.deploy().eval(),
            "MOFA(base), N=4": MOFA(base, 4)}


def cpu_peak_mib(name: str, size: str, threads: int) -> float:
    """Max-RSS growth (MiB) of a fresh process extracting once with model ``name``."""
    out = subprocess.run([sys.executable, __file__, "--_memory", name, size, "--threads", str(threads)],
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _memory_child(name: str, size: str) -> None:
    model = make_models()[name]
    w, h = map(int, size.split("x"))
    x = torch.rand(1, 1, h, w)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():
        model.extract(x)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", nargs="+", default=["640x360", "1600x1200"])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--_memory", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args._memory:
        return _memory_child(*args._memory)
    dev = torch.device(args.device)

    models = make_models()
    base, rkf = models["base"], models["rkf (unfused, N=4 branches)"]
    for m in models.values():
        m.to(dev)
    n_params = sum(p.numel() for p in base.parameters())
    print(f"device={dev} threads={args.threads} params(base)={n_params:,} "
          f"params(rkf)={sum(p.numel() for p in rkf.parameters()):,} "
          f"GFLOPs/MP(base)={conv_flops_per_mp(base.cpu()) / 1e9:.2f}")
    base.to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    print("\n| model | size | median s/image | ratio to base | peak MiB |\n|---|---|---|---|---|")
    for size in args.sizes:
        w, h = map(int, size.split("x"))
        x = torch.rand(1, 1, h, w, device=dev)
        times = {k: [] for k in models}
        peaks = {k: 0.0 for k in models}
        with torch.no_grad():
            for m in models.values():  # warm-up
                m.extract(x)
            for _ in range(args.repeats):
                for k, m in models.items():
                    if dev.type == "cuda":
                        torch.cuda.reset_peak_memory_stats()
                    sync()
                    t = time.perf_counter()
                    m.extract(x)
                    sync()
                    times[k].append(time.perf_counter() - t)
                    if dev.type == "cuda":
                        peaks[k] = max(peaks[k], torch.cuda.max_memory_allocated() / 2**20)
        ref = statistics.median(times["base"])
        for k in models:
            med = statistics.median(times[k])
            peak = peaks[k] if dev.type == "cuda" else cpu_peak_mib(k, size, args.threads)
            peak = f"{peak:.0f}"
            print(f"| {k} | {size} | {med:.3f} | {med / ref:.2f} | {peak} |")


if __name__ == "__main__":
    main()
