"""DLED on real photographs: the 100 BSDS500 validation photos of ../shared/data/bsds500_val100,
each darkened to the paper's lights' levels, against the fixed Canny and the automatic-threshold
Canny baselines. Ground truth = fixed Canny(50, 100) of the original photograph (the paper's
method). The network was trained on simulated bins only: this is a check on real images.

Darkening (``ppf_meam_train.augment.darken`` with its exposure pinned): "B" exposure 1/4, "C"
1/12, "D" 1/30, each with Brooks et al. shot + read noise, an illumination ramp and 8-bit
quantisation; seeds fixed per photo.

    pip install ./training .   # torch not needed at run time here, but the package pulls it
    python benchmarks/bench_dled_bsds.py [--data ../shared/data/bsds500_val100] [--start 0]
        [--limit 100] [--model dled.onnx] [--write-sets DIR]

--start / --limit take photos start .. start + limit - 1 (sorted by name); --model scores
another exported model than the shipped one. --write-sets DIR writes those photos with their
darkened shots as captured image sets (DIR/<photo>/bright.png, dark_B.png, ...: the layout
`ppf-meam-train train` reads) instead of scoring, so that a model can be fine-tuned on some
photos and checked on the others. (The photographs are for research use: a model trained on
them is not one to ship.)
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
    ap.add_argument("--start", type=int, default=0, help="first photo (index in name order)")
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model", default=None, help="exported DLED model to score (default: the shipped one)")
    ap.add_argument("--write-sets", default=None, metavar="DIR", help="write the photos as captured image sets instead of scoring")
    args = ap.parse_args()
    if args.start < 0 or args.limit < 1:
        raise SystemExit("--start must be >= 0 and --limit >= 1")
    photos = sorted((Path(args.data) / "images").glob("*.jpg"))[args.start : args.start + args.limit]
    if not photos:
        raise SystemExit(f"no photographs in {args.data}/images from --start {args.start} (the data folder is outside the repository)")
    sets = []
    for p in photos:
        # Seeds by the photo's index in the whole folder: a photo gets the same shots whatever --start.
        k = args.start + len(sets)
        gray = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY)
        shots = {"A": gray}
        for j, (name, e) in enumerate(LEVELS.items()):
            cfg = DarkenConfig(exposure=(e, e))
            shots[name] = darken(gray, np.random.default_rng([k, j]), cfg)
        sets.append(ImageSet.from_shots(p.stem, "A", shots))
    if args.write_sets:
        for s in sets:
            folder = Path(args.write_sets) / s.name
            folder.mkdir(parents=True, exist_ok=True)
            for light, img in s.shots.items():
                cv2.imwrite(str(folder / ("bright.png" if light == "A" else f"dark_{light}.png")), img)
        print(f"wrote {len(sets)} captured image sets (photos {args.start}-{args.start + len(sets) - 1}) to {args.write_sets}")
        return
    dled = DLED(args.model, num_threads=args.threads)
    methods = {"dled": dled, **BASELINES}
    results = evaluate_methods(sets, methods)
    which = "the shipped model" if args.model is None else args.model
    print(f"{len(sets)} BSDS500 photographs (from {args.start}), ground truth = Canny(50, 100) of the original; DLED = {which}")
    print(format_table(results))


if __name__ == "__main__":
    main()
