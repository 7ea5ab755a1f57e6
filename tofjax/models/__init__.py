"""ToFormer as thin Flax (linen) modules over the kernels of `tofjax.ops`.

Submodule names mirror the torch reference's state-dict names ("0", "1" for sequential
children), so converting reference weights is a mechanical renaming (see `tofjax.interop`).
"""
