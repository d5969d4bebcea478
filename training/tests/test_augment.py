import numpy as np
import pytest

from ppf_meam_train.augment import DarkenConfig, darken, random_crop, random_flip
from ppf_meam_train.data import CropDataset, ImageSet


def test_darken_keeps_dtype_shape_and_darkens():
    rng = np.random.default_rng(0)
    img = rng.integers(60, 250, size=(40, 50), dtype=np.uint8)
    out = darken(img, np.random.default_rng(1), DarkenConfig(exposure=(0.1, 0.2), gradient=0.4))
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert out.mean() < 0.3 * img.mean()
    # Same generator state, same result: no hidden randomness.
    again = darken(img, np.random.default_rng(1), DarkenConfig(exposure=(0.1, 0.2), gradient=0.4))
    assert np.array_equal(out, again)


def test_darken_noise_follows_signal():
    # Shot noise grows with intensity (Brooks et al.): a bright flat patch is noisier than a dark one.
    cfg = DarkenConfig(exposure=(1.0, 1.0), gradient=0.0, shot_noise=(1e-2, 1e-2))
    bright = darken(np.full((200, 200), 240, np.uint8), np.random.default_rng(0), cfg).astype(float)
    dark = darken(np.full((200, 200), 20, np.uint8), np.random.default_rng(0), cfg).astype(float)
    assert bright.std() > 2 * dark.std() > 0


def test_darken_rejects_bad_input():
    with pytest.raises(ValueError, match="uint8"):
        darken(np.zeros((4, 4), np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError, match="exposure"):
        DarkenConfig(exposure=(0.5, 0.1))


def test_crop_and_flip_move_images_together():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, size=(30, 20), dtype=np.uint8)
    b = a.copy()
    ca, cb = random_crop((a, b), 16, rng)
    assert ca.shape == (16, 16) and np.array_equal(ca, cb)
    # Smaller than the crop: padded, not an error.
    pa, _ = random_crop((a, b), 32, rng)
    assert pa.shape == (32, 32)
    for seed in range(8):
        fa, fb = random_flip((ca, cb), np.random.default_rng(seed))
        assert np.array_equal(fa, fb) and fa.flags.c_contiguous


def test_crop_dataset_ranges_dtypes_and_alignment():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 2, size=(48, 64), dtype=np.uint8) * 255
    # Ground truth set to the bright image itself, so input and target must match pixel for pixel.
    s = ImageSet("t", "bright", {"bright": img, "dark_0": (img // 8).astype(np.uint8)}, img, img.copy())
    ds = CropDataset([s], crop=32, synthetic=3, repeats=2, seed=5)
    assert len(ds) == 2 * (2 + 3)
    for e in (0, 1):
        ds.set_epoch(e)
        for i in range(len(ds)):
            x, y = ds[i]
            assert x.dtype == y.dtype and str(x.dtype) == "torch.float32"
            assert tuple(x.shape) == tuple(y.shape) == (1, 32, 32)
            assert 0.0 <= float(x.min()) and float(x.max()) <= 1.0
            assert set(np.unique(y.numpy())) <= {0.0, 1.0}
            if ds.items[i][1] == "bright":
                assert np.array_equal(x.numpy() > 0.5, y.numpy() > 0.5)
    # Reproducible per (seed, epoch, index), different across epochs.
    ds.set_epoch(3)
    a = ds[1][0]
    ds.set_epoch(4)
    b = ds[1][0]
    ds.set_epoch(3)
    assert np.array_equal(a.numpy(), ds[1][0].numpy()) and not np.array_equal(a.numpy(), b.numpy())


def test_image_sets_smaller_than_the_crop_are_warned_of(caplog):
    img = np.zeros((48, 64), np.uint8)
    s = ImageSet("small/0", "bright", {"bright": img}, img, img.copy())
    with caplog.at_level("WARNING", logger="ppf_meam_train.data"):
        CropDataset([s], crop=48)
    assert not caplog.text
    with caplog.at_level("WARNING", logger="ppf_meam_train.data"):
        CropDataset([s], crop=56)
    assert "1 of 1 image sets are smaller than the 56 px crop (first: small/0)" in caplog.text
