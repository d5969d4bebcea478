"""DLED on real photographs: the 100 BSDS500 validation photos of ../shared/data/bsds500_val100,
each darkened to the paper's lights' levels, against the fixed Canny and the automatic-threshold
Canny baselines. Ground truth = fixed Canny(50, 100) of the original photograph (the paper's
method). The network was trained on simulated bins only: this is a check on real images.

Darkening (``ppf_meam_train.augment.darken`` with its exposure pinned): "B" exposure 1/4, "C"
1/12, "D" 1/30, each with Brooks et al. shot + read noise, an illumination ramp and 8-bit
quantisation; seeds fixed per photo.

    pip install ./training .   # torch not needed at run time here, but the package pulls it
    python benchmarks/bench_dled_bsds.py [--data ../shared/data/bsds500_val100] [--limit 100]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

LEVELS = {"B": 1 / 4, "C": 1 / 12, "D": 1 / 30}


def main() -> None:
    from ppf_meam_train.augment import DarkenConfig, darken
    from ppf_meam_train.data import ImageSet
    from ppf_meam_train.evaluate import BASELINES, evaluate_methods, format_table

    from ppf_meam.dled import DLED

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "bsds500_val100"))
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    photos = sorted((Path(args.data) / "images").glob("*.jpg"))[: args.limit]
    if not photos:
        raise SystemExit(f"no photographs in {args.data}/images (the data folder is outside the repository)")
    sets = []
    for k, p in enumerate(photos):
        gray = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY)
        shots = {"A": gray}
        for j, (name, e) in enumerate(LEVELS.items()):
            cfg = DarkenConfig(exposure=(e, e))
            shots[name] = darken(gray, np.random.default_rng([k, j]), cfg)
        sets.append(ImageSet.from_shots(p.stem, "A", shots))
    dled = DLED(num_threads=args.threads)
    methods = {"dled": dled, **BASELINES}
    results = evaluate_methods(sets, methods)
    print(f"{len(sets)} BSDS500 photographs, ground truth = Canny(50, 100) of the original; DLED = the shipped model")
    print(format_table(results))


if __name__ == "__main__":
    main()
