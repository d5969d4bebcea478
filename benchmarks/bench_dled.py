"""DLED per 1280 x 1024 camera frame on the given threads: network (onnxruntime, padding,
binarising) and Hilditch thinning timed apart, median and minimum over --repeats runs, on a
simulated bin image under light C (the shipped model).

    python benchmarks/bench_dled.py [--threads 2] [--repeats 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ppf_meam.dled import DLED, thin_edges
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.scene import simulate_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    image = simulate_scene(builtin_part("l_bracket"), 12, rng=np.random.default_rng(0), lights=("C",), num_threads=args.threads).images["C"]
    dled = DLED(num_threads=args.threads)
    dled(image)  # warm-up: onnxruntime allocates on the first run
    net, thin = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        binary = dled.probability(image) > dled.threshold
        t1 = time.perf_counter()
        thin_edges(binary)
        t2 = time.perf_counter()
        net.append((t1 - t0) * 1e3)
        thin.append((t2 - t1) * 1e3)
    total = np.add(net, thin)
    print(f"{image.shape[1]} x {image.shape[0]}, {args.threads} threads, {args.repeats} runs ({dled!r})")
    for name, v in (("network + binarise", net), ("Hilditch thinning", thin), ("DLED total", total)):
        print(f"{name:20s} median {np.median(v):6.1f} ms, min {np.min(v):6.1f} ms")


if __name__ == "__main__":
    main()
