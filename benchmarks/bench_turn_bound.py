"""The best success rate any estimator can reach on a part's simulated bins, by the paper
table's rule (5 poses per scene, right = MSSD < 0.1 D), when a part whose half turn the
camera cannot tell from it is a coin toss.

- ridged plate: a plate lying ridges down shows a plain rectangle: it and its half turn about
  its normal put the same surface in the same place, so no view tells them apart, while MSSD
  calls one of them wrong (the ridges, unseen, lie elsewhere). A plate lying ridges up (its
  model +z towards the camera) is decidable.
- drilled block: seen from the side, the block is a plain box and its through holes (along
  its z) are out of sight; its half turns about its box axes fit it as well. A block showing
  either end of its holes (model +z or -z towards the camera) is decidable.

A decidable part also has to be visible enough to be found (``--visible``, the share of it the
camera sees). Per scene: with ``n`` decidable parts, at best ``min(n, 5)`` poses are sure and
the rest of the 5 are right half the time.

    python benchmarks/bench_turn_bound.py [--part ridged_plate|drilled_block]
        [--cache /tmp/ppf-meam-bins] [--scenes 20] [--visible 0.5] [--facing 0.3]

``--facing``: the least cosine between the deciding face's normal and the line of sight to
the camera. The bins are the paper table's (simulated into --cache if missing).
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_paper_table import cached_bins

POSES_PER_SCENE = 5
#: Per part: whether the deciding face is the model's +z face alone (True) or either z face.
ONE_SIDED = {"ridged_plate": True, "drilled_block": False}


def decidable(T_cam_model: np.ndarray, visible: float, min_visible: float, min_facing: float, *, one_sided: bool) -> bool:
    """Whether one part's deciding face (model +z, or either z face unless ``one_sided``)
    turns towards the camera by at least ``min_facing`` in cosine, the part at least
    ``min_visible`` visible."""
    towards_camera = -T_cam_model[:3, 3] / np.linalg.norm(T_cam_model[:3, 3])
    facing = float(T_cam_model[:3, 2] @ towards_camera)
    return bool(visible >= min_visible and (facing if one_sided else abs(facing)) >= min_facing)


def decidable_parts(T_cam_model: np.ndarray, visible: np.ndarray, min_visible: float, min_facing: float, *, one_sided: bool) -> int:
    """Parts of one scene that are :func:`decidable`."""
    return sum(decidable(T, v, min_visible, min_facing, one_sided=one_sided) for T, v in zip(T_cam_model, visible))


def best_rate(decidable: list[int], k: int = POSES_PER_SCENE) -> float:
    """Mean over scenes of the best expected share of right poses among ``k``."""
    return float(np.mean([(min(n, k) + 0.5 * max(0, k - n)) / k for n in decidable]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="ridged_plate", choices=sorted(ONE_SIDED))
    ap.add_argument("--cache", default="/tmp/ppf-meam-bins")
    ap.add_argument("--scenes", type=int, default=20, help="scenes of the cached dataset (its folder name)")
    ap.add_argument("--visible", type=float, default=0.5)
    ap.add_argument("--facing", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    ds = cached_bins(args.part, args.cache, args.scenes, 12, args.threads)
    counts = [decidable_parts(ds[i].T_cam_model, ds[i].visib_camera, args.visible, args.facing, one_sided=ONE_SIDED[args.part]) for i in range(len(ds))]
    print(f"{args.part}, {len(ds)} bins: parts showing their deciding face and >= {args.visible:.0%} visible per scene: {counts}")
    print(f"scenes with >= {POSES_PER_SCENE}: {sum(n >= POSES_PER_SCENE for n in counts)} of {len(counts)}")
    print(f"best success rate by MSSD with {POSES_PER_SCENE} poses per scene: {100 * best_rate(counts):.1f} %")


if __name__ == "__main__":
    main()
