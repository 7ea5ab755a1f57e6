"""tofjax: ToFormer depth completion in JAX/Flax.

Batch format shared by the data pipeline, the model and the training loop (NHWC, float32):

  rgb           (B, H, W, 3)  colour in [0, 1], no mean/std normalisation.
  sparse_depth  (B, H, W, 1)  ToF (or ToF&Visual) depth in metres, 0 = missing.
  points        (B, N, 8)     per point [v-240, u-320, x, y, z, r, g, b]: (v, u) pixel row/column
                              of a valid sparse pixel, (x, y, z) its back-projection in metres
                              (camera frame), (r, g, b) the colour there in [0, 1].
  point_mask    (B, N)        bool, True for real points, False for padding.
  gt            (B, H, W, 1)  ground-truth depth in metres, 0 = invalid (training/eval only).
  K             (B, 4)        intrinsics (fx, fy, cx, cy) in pixels for this H x W.
"""

__version__ = "0.1.0"
