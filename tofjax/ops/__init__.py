"""Parameter-free, jittable kernels of ToFormer. Every function is pure; shapes are in docstrings."""
