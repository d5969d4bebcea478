"""DLED per 1280 x 1024 camera frame on the given threads, on a simulated bin image under light
C: the whole detector as ``estimate`` calls it (``DLED()(image)``), and apart, the network with
its binarisation (``DLED(thin=False)``) and the Hilditch thinning of that map; median and
minimum over --repeats runs; and the CPU time the process spends in the half second after a
frame, while it waits (onnxruntime's threads spinning: time the Rust core's pool, which runs
next in ``estimate``, would lose). ``--against OTHER.onnx`` times a second model in the same
runs (alternated per repeat, so both see the same machine) and says whether its edges are the
same.

    python benchmarks/bench_dled.py [--threads 2] [--repeats 30] [--model FILE.onnx] [--against FILE.onnx]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ppf_meam.dled import DLED, thin_edges
from ppf_meam.parts import builtin_part
from ppf_meam.simulation.scene import simulate_scene


def _ms(fn, *args) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn(*args)
    return (time.perf_counter() - t0) * 1e3, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--model", default=None, help="the .onnx to time (default: the shipped model)")
    ap.add_argument("--against", default=None, help="a second .onnx, timed alternately with the first")
    args = ap.parse_args()
    image = simulate_scene(builtin_part("l_bracket"), 12, rng=np.random.default_rng(0), lights=("C",), num_threads=args.threads).images["C"]
    models = {"model": args.model} | ({"against": args.against} if args.against else {})
    detectors = {k: (DLED(p, num_threads=args.threads), DLED(p, thin=False, num_threads=args.threads)) for k, p in models.items()}
    times: dict[str, dict[str, list[float]]] = {k: {"DLED total": [], "network + binarise": [], "Hilditch thinning": []} for k in models}
    edges = {}
    for whole, unthinned in detectors.values():
        whole(image)  # warm-up: onnxruntime allocates on the first run
        unthinned(image)
    for _ in range(args.repeats):
        for k, (whole, unthinned) in detectors.items():
            t, edges[k] = _ms(whole, image)
            times[k]["DLED total"].append(t)
            t, binary = _ms(unthinned, image)
            times[k]["network + binarise"].append(t)
            times[k]["Hilditch thinning"].append(_ms(thin_edges, binary)[0])
    print(f"{image.shape[1]} x {image.shape[0]}, {args.threads} threads, {args.repeats} runs")
    for k, (whole, _) in detectors.items():
        print(f"{k}: {whole!r}")
        for name, v in times[k].items():
            print(f"  {name:20s} median {np.median(v):6.1f} ms, min {np.min(v):6.1f} ms")
    for k, (whole, _) in detectors.items():
        whole(image)
        c0 = time.process_time()
        time.sleep(0.5)
        print(f"{k}: CPU time in the 0.5 s after a frame {(time.process_time() - c0) * 1e3:.0f} ms")
    if args.against:
        same = np.array_equal(edges["model"], edges["against"])
        ratio = np.median(times["model"]["DLED total"]) / np.median(times["against"]["DLED total"])
        print(f"edges the same: {same}; DLED total, model / against: {ratio:.2f}")


if __name__ == "__main__":
    main()
