"""Sample assembly (points, mask, multi-scale GT) and augmentations."""

import numpy as np

from tofjax.data.augment import AugmentConfig, augment, color_jitter, free_form_mask
from tofjax.data.sample import assemble_sample, max_pool2, multiscale_gt, sparse_to_points

K = np.array([50.0, 60.0, 31.5, 23.5])


def test_points_format_and_padding():
    sparse = np.zeros((48, 64), np.float32)
    sparse[10, 20], sparse[30, 5] = 2.0, 4.0
    rgb = np.random.default_rng(0).random((48, 64, 3), dtype=np.float32)
    pts, mask = sparse_to_points(sparse, rgb, K, 8, np.random.default_rng(0))
    assert pts.shape == (8, 8) and pts.dtype == np.float32 and mask.tolist() == [True] * 2 + [False] * 6
    np.testing.assert_allclose(pts[0], [10 - 240, 20 - 320, (20 - 31.5) / 50 * 2, (10 - 23.5) / 60 * 2, 2.0,
                                        *rgb[10, 20]], rtol=1e-6)
    assert (np.floor(pts[:2, 0] + 240) == [10, 30]).all() and (np.floor(pts[:2, 1] + 320) == [20, 5]).all()
    assert not pts[2:].any()


def test_subsample_is_keyed_and_empty_is_all_masked():
    sparse = np.random.default_rng(1).random((48, 64)).astype(np.float32) + 0.5
    rgb = np.zeros((48, 64, 3), np.float32)
    a, ma = sparse_to_points(sparse, rgb, K, 100, np.random.default_rng([0, 7]))
    b, _ = sparse_to_points(sparse, rgb, K, 100, np.random.default_rng([0, 7]))
    c, _ = sparse_to_points(sparse, rgb, K, 100, np.random.default_rng([0, 8]))
    assert ma.all() and np.array_equal(a, b) and not np.array_equal(a, c)
    s = assemble_sample(np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64)), np.ones((48, 64)), K, 16,
                        np.random.default_rng(0), max_depth=40.0)
    assert not s["point_mask"].any() and not s["points"].any() and s["sparse_depth"].shape == (48, 64, 1)
    assert s["gt"].shape == (48, 64, 1) and s["K"].dtype == np.float32 and s["rgb"].dtype == np.float32


def test_multiscale_gt_max_pool():
    g = np.arange(16, dtype=np.float32).reshape(4, 4)
    np.testing.assert_array_equal(max_pool2(g), [[5, 7], [13, 15]])
    g0, g2, g4 = multiscale_gt(np.random.default_rng(0).random((48, 64, 1)).astype(np.float32))
    assert g2.shape == (24, 32, 1) and g4.shape == (12, 16, 1) and g4.max() == g0.max()


def test_augment_deterministic_and_flip():
    rng = np.random.default_rng(0)
    rgb = rng.random((48, 64, 3), dtype=np.float32)
    sparse = np.where(rng.random((48, 64)) < 0.1, 2.0, 0.0).astype(np.float32)
    gt = rng.random((48, 64)).astype(np.float32) + 1
    out1 = augment(rgb, sparse, gt, K, np.random.default_rng(5))
    out2 = augment(rgb, sparse, gt, K, np.random.default_rng(5))
    assert all(np.array_equal(a, b) for a, b in zip(out1, out2))
    cfg = AugmentConfig(flip_p=1.0, rotation_deg=0.0, brightness=0, contrast=0, saturation=0, hue=0,
                        depth_noise_p=0, hole_p=0)
    r, s, g, k = augment(rgb, sparse, gt, K, np.random.default_rng(0), cfg)
    np.testing.assert_array_equal(s, sparse[:, ::-1])
    np.testing.assert_allclose(r, rgb[:, ::-1], atol=1e-5)
    assert k[2] == 63 - K[2]
    # Nearest rotation never invents depth values.
    cfg = AugmentConfig(flip_p=0, depth_noise_p=0, hole_p=0)
    _, s, g, _ = augment(rgb, sparse, gt, K, np.random.default_rng(1), cfg)
    assert set(np.unique(s)) <= {0.0, 2.0} and set(np.unique(g)) <= set(np.unique(gt)) | {0.0}


def test_jitter_and_holes():
    rgb = np.random.default_rng(0).random((48, 64, 3), dtype=np.float32)
    j = color_jitter(rgb, np.random.default_rng(0))
    assert j.shape == rgb.shape and j.min() >= 0 and j.max() <= 1 and not np.allclose(j, rgb)
    m = free_form_mask(48, 64, np.random.default_rng(0))
    assert m.dtype == bool and 0 < m.mean() < 0.9
    cfg = AugmentConfig(flip_p=0, rotation_deg=0, hole_p=1.0, depth_noise_p=1.0)
    sparse = np.full((48, 64), 3.0, np.float32)
    _, s, _, _ = augment(rgb, sparse, sparse, K, np.random.default_rng(2), cfg)
    assert (s == 0).any() and 0.5 < np.std(s[s > 0]) / 0.05 / 3.0 < 2


def test_color_jitter_is_the_plain_expression_bit_for_bit():
    """The in-place colour jitter gives exactly the values of the plain torchvision-order formula
    (brightness, contrast about the grey mean, saturation about the grey image, hue in HSV), so a
    faster loader moves no trained number."""
    import cv2

    def plain(rgb, rng, cfg=AugmentConfig()):
        b, c = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness), rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
        s, h = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation), rng.uniform(-cfg.hue, cfg.hue)
        grey = np.array([0.299, 0.587, 0.114], np.float32)
        out = np.clip(rgb * b, 0, 1)
        out = np.clip((out @ grey).mean() + c * (out - (out @ grey).mean()), 0, 1)
        g = (out @ grey)[..., None]
        out = np.clip(g + s * (out - g), 0, 1).astype(np.float32)
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * h) % 360.0
        return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 1).astype(np.float32)

    rgb = np.random.default_rng(5).random((48, 64, 3), dtype=np.float32)
    rgb[:4] = 1.0  # saturated and black pixels: the clips bite
    rgb[4:8] = 0.0
    for seed in range(8):
        got, want = color_jitter(rgb, np.random.default_rng(seed)), plain(rgb, np.random.default_rng(seed))
        assert got.dtype == np.float32 and np.array_equal(got, want), seed
