"""Comparing the converted model with a reference forward pass: the fixture's inputs as a batch,
one run of the converted weights, tolerances and the kNN tie rule (the `tofjax parity` command,
tofjax/commands/parity.py, prints the verdicts)."""

from __future__ import annotations

import os

import numpy as np

from tofjax.errors import InputError, MissingFileError


TENSORS = ("enc_0", "enc_1", "enc_2", "enc_3", "enc_4", "branch3d", "pred_init", "pred_2",
           "pred_4", "guide", "conf", "pred")
KNN_KEYS = ("knn_idx_1", "knn_idx_2", "knn_idx_3")
TIE_ULPS = 8.0


def load_io(path: str) -> dict[str, np.ndarray]:
    """Read an IO fixture; one-line errors for a missing file or missing inputs."""
    if not os.path.isfile(path):
        raise MissingFileError(f"{path}: no such IO file")
    with np.load(path, allow_pickle=False) as data:
        io = {k: np.asarray(data[k]) for k in data.files}
    missing = [k for k in ("rgb", "dep", "pc") if k not in io]
    if missing:
        raise InputError(f"{path}: missing input arrays {missing} (need rgb, dep, pc)")
    return io


def io_to_batch(io: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """NCHW fixture inputs -> the tofjax NHWC batch. Every point counts as real: the reference
    has no mask and keeps its zero-padded points (at pixel (240, 320)), so parity does too."""
    pc = io["pc"].transpose(0, 2, 1).astype(np.float32)
    return {"rgb": io["rgb"].transpose(0, 2, 3, 1).astype(np.float32),
            "sparse_depth": io["dep"].transpose(0, 2, 3, 1).astype(np.float32),
            "points": pc, "point_mask": np.ones(pc.shape[:2], bool)}


def run_model(variables, cfg, batch, knn_override=None) -> dict[str, np.ndarray]:
    """Forward pass in eval mode -> {name: NCHW numpy} for TENSORS plus knn_* intermediates."""
    import jax

    from tofjax.models.toformer import ToFormer

    def forward(v, b, kn):
        return ToFormer(cfg).apply(v, b, return_intermediates=True, knn_override=kn)

    out = jax.jit(forward)(variables, batch, knn_override)
    flat = {**out["intermediates"], "pred": out["pred"]}
    result = {}
    for name, value in flat.items():
        value = np.asarray(value)
        result[name] = value.transpose(0, 3, 1, 2) if value.ndim == 4 else value
    return result


def compare(ours: np.ndarray, ref: np.ndarray, atol: float, rtol: float) -> tuple[float, float, bool]:
    """-> (max abs diff, max diff relative to max(1, max|ref|), pass)."""
    if ours.shape != ref.shape:
        return float("inf"), float("inf"), False
    diff = np.abs(ours.astype(np.float64) - ref)
    scale = max(1.0, float(np.abs(ref).max(initial=0.0)))
    ok = bool(np.all(diff <= atol * scale + rtol * np.abs(ref)))
    return float(diff.max(initial=0.0)), float(diff.max(initial=0.0) / scale), ok


def knn_agreement(features: np.ndarray, ref_idx: np.ndarray, k: int) -> tuple[int, int]:
    """Own kNN on `features` (B, N, C) vs the reference's (B, N, k) indices.

    -> (points whose neighbour sets differ, of those the ones not explained by a k-th-distance tie).
    """
    import jax.numpy as jnp

    from tofjax.ops.knn import knn

    own = np.asarray(knn(jnp.asarray(features), k))
    f = features.astype(np.float64)
    eps = float(np.finfo(np.float32).eps)
    differ = not_tie = 0
    for b in range(f.shape[0]):
        sq = np.sum(f[b] ** 2, axis=-1)
        for i in range(f.shape[1]):
            swapped = set(own[b, i].tolist()) ^ set(ref_idx[b, i].tolist())
            if not swapped:
                continue
            differ += 1
            dist = np.sum((f[b] - f[b, i]) ** 2, axis=-1)
            kth = np.partition(dist, k - 1)[k - 1]
            js = np.fromiter(swapped, int)
            if np.any(np.abs(dist[js] - kth) > TIE_ULPS * eps * (sq[i] + sq[js])):
                not_tie += 1
    return differ, not_tie


def forward_parity(state_dict: str, io_path: str, *, reference_knn: bool = False, atol_intermediates: float = 1e-4,
                   rtol: float = 0.0, pred_atol: float = 1e-3, compute_dtype: str = "float32"):
    """Our forward pass with the reference's weights against its recorded one -> (rows, all_ok):
    rows (tensor, max abs / kNN column, max rel / tie column, "pass" | "FAIL" | "info").

    Each tensor passes within atol x max(1, max|ref|) (+ rtol x |ref|); pred within pred_atol.
    With our own kNN (reference_knn False), tensors after the first EdgeConv are judged only if
    every kNN set matches (they legitimately differ at tie choices), else reported as "info".
    """
    from tofjax.interop.torch_convert import load_reference_variables
    from tofjax.models.toformer import check_input_size, model_config

    io = load_io(io_path)
    batch = io_to_batch(io)
    check_input_size(*batch["rgb"].shape[1:3])
    cfg = model_config()
    cfg.compute_dtype = compute_dtype
    if "knn_idx_1" in io:  # a reference run with another k: match it
        cfg.knn_k = int(io["knn_idx_1"].shape[-1])
    variables = load_reference_variables(state_dict, cfg)

    have_knn = all(k in io for k in KNN_KEYS)
    if reference_knn and not have_knn:
        raise InputError(f"{io_path}: reference_knn needs {list(KNN_KEYS)}")
    fed = run_model(variables, cfg, batch, tuple(io[k] for k in KNN_KEYS)) if have_knn else None
    ours = fed if reference_knn else run_model(variables, cfg, batch)

    rows, all_ok = [], True
    knn_exact = True
    if have_knn:
        for i, key in enumerate(KNN_KEYS, 1):
            differ, not_tie = knn_agreement(fed[f"knn_features_{i}"], io[key], cfg.knn_k)
            knn_exact &= differ == 0
            ok = not_tie == 0
            all_ok &= ok or reference_knn
            status = ("pass" if ok else "FAIL") if not reference_knn else "info"
            rows.append((key, f"{differ} sets differ", f"{not_tie} not at ties", status))
    for name in TENSORS:
        if name not in io:
            continue
        atol = pred_atol if name == "pred" else atol_intermediates
        max_abs, max_rel, ok = compare(ours[name], io[name], atol, rtol)
        # With own kNN, tensors after the first EdgeConv legitimately differ at tie choices.
        judged = reference_knn or name in ("enc_0", "pred") or knn_exact
        all_ok &= ok or not judged
        status = ("pass" if ok else "FAIL") if judged else "info"
        rows.append((name, f"{max_abs:.3e}", f"{max_rel:.3e}", status))

    return rows, all_ok
