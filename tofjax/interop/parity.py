"""`tofjax parity`: run converted reference weights on a reference forward pass and compare.

    tofjax parity --state_dict S.npz --io IO.npz [--reference_knn] [--atol A] [--rtol R]
    tofjax parity --state_dict S.npz --io IO.npz --train_step TS.npz [--all_tensors]

(hyphenated spellings such as --state-dict work too)

IO.npz is the fixture format of `shared/reference/fixtures/README.md` (NCHW float32): inputs
rgb, dep, pc (B, 8, N); any of enc_0..enc_4, branch3d, pred_init, pred_2, pred_4, guide, conf,
pred; optionally knn_idx_1..3 (B, N, k). One row per tensor present; exit status 1 when any fails. With --train_step, one training step
is checked instead (see `tofjax.interop.train_parity`).

Tolerances: a tensor passes when |ours - ref| <= atol * max(1, max|ref|) + rtol * |ref| everywhere
(atol 1e-4 for intermediates, --pred_atol 1e-3 for pred, whose offsets and affinities the
reference rounds to float16).

kNN: the first EdgeConv sees raw pixel offsets, so float32 ties at the k-th distance are common
and which tied neighbour wins depends on summation order. With --reference_knn the reference's
indices are fed in and every tensor is checked. Without it tofjax's own kNN runs: each layer's
neighbour sets are compared with the reference's on the same layer inputs (taken from a run fed
with the reference's earlier choices), a differing set passes only when every swapped neighbour
ties with the k-th distance within float32 rounding of the reference's formula (8 ulp of
|x_i|^2 + |x_j|^2), and pred must still match; tensors downstream of a tie are reported only.
"""

from __future__ import annotations

import os

import numpy as np

from tofjax.commands.common import CheckFailed, UsageError, one_line_errors, parse, require

TENSORS = ("enc_0", "enc_1", "enc_2", "enc_3", "enc_4", "branch3d", "pred_init", "pred_2",
           "pred_4", "guide", "conf", "pred")
KNN_KEYS = ("knn_idx_1", "knn_idx_2", "knn_idx_3")
TIE_ULPS = 8.0


def load_io(path: str) -> dict[str, np.ndarray]:
    """Read an IO fixture; one-line errors for a missing file or missing inputs."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such IO file")
    with np.load(path) as data:
        io = {k: np.asarray(data[k]) for k in data.files}
    missing = [k for k in ("rgb", "dep", "pc") if k not in io]
    if missing:
        raise ValueError(f"{path}: missing input arrays {missing} (need rgb, dep, pc)")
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


def _define(fv):
    from absl import flags

    flags.DEFINE_string("state_dict", None, "reference weights (.npz keyed by torch names, or .pt/.pth)",
                        flag_values=fv)
    flags.DEFINE_string("io", None, "reference forward pass (.npz, fixture format)", flag_values=fv)
    flags.DEFINE_bool("reference_knn", False, "feed the reference's kNN indices", flag_values=fv)
    flags.DEFINE_float("atol", 1e-4, "intermediates: tolerance x max(1, max|ref|)", flag_values=fv)
    flags.DEFINE_float("rtol", 0.0, "extra tolerance relative to |ref|", flag_values=fv)
    flags.DEFINE_float("pred_atol", 1e-3, "tolerance for pred", flag_values=fv)
    flags.DEFINE_string("train_step", None,
                        "check one training step against this reference fixture (.npz; its _fp64 "
                        "twin beside it is read when present) instead of the forward pass",
                        flag_values=fv)
    flags.DEFINE_bool("all_tensors", False,
                      "--train_step: print every tensor's verdict, not only the failures", flag_values=fv)


@one_line_errors("tofjax parity")
def main(argv: list[str]) -> int:
    args = parse("tofjax parity", argv, _define, doc=__doc__)
    require(args, "state_dict", "io")
    if args.train_step is not None:
        from tofjax.interop import train_parity

        if not train_parity.run(args.state_dict, args.io, args.train_step, verbose=args.all_tensors):
            raise CheckFailed("the training step does not match the reference (rows marked FAIL)")
        return 0
    from tofjax.interop.torch_convert import load_reference_variables
    from tofjax.models.toformer import check_input_size, model_config

    io = load_io(args.io)
    batch = io_to_batch(io)
    check_input_size(*batch["rgb"].shape[1:3])
    cfg = model_config()
    if "knn_idx_1" in io:  # a reference run with another k: match it
        cfg.knn_k = int(io["knn_idx_1"].shape[-1])
    variables = load_reference_variables(args.state_dict, cfg)

    have_knn = all(k in io for k in KNN_KEYS)
    if args.reference_knn and not have_knn:
        raise UsageError(f"{args.io}: --reference_knn needs {list(KNN_KEYS)}")
    fed = run_model(variables, cfg, batch, tuple(io[k] for k in KNN_KEYS)) if have_knn else None
    ours = fed if args.reference_knn else run_model(variables, cfg, batch)

    rows, all_ok = [], True
    knn_exact = True
    if have_knn:
        for i, key in enumerate(KNN_KEYS, 1):
            differ, not_tie = knn_agreement(fed[f"knn_features_{i}"], io[key], cfg.knn_k)
            knn_exact &= differ == 0
            ok = not_tie == 0
            all_ok &= ok or args.reference_knn
            status = ("pass" if ok else "FAIL") if not args.reference_knn else "info"
            rows.append((key, f"{differ} sets differ", f"{not_tie} not at ties", status))
    for name in TENSORS:
        if name not in io:
            continue
        atol = args.pred_atol if name == "pred" else args.atol
        max_abs, max_rel, ok = compare(ours[name], io[name], atol, args.rtol)
        # With own kNN, tensors after the first EdgeConv legitimately differ at tie choices.
        judged = args.reference_knn or name in ("enc_0", "pred") or knn_exact
        all_ok &= ok or not judged
        status = ("pass" if ok else "FAIL") if judged else "info"
        rows.append((name, f"{max_abs:.3e}", f"{max_rel:.3e}", status))

    mode = "reference kNN fed" if args.reference_knn else "own kNN"
    print(f"parity ({mode}): {args.state_dict} on {args.io}")
    print(f"{'tensor':<10} {'max abs diff':>18} {'max rel diff':>20}  result")
    for name, a, r, s in rows:
        print(f"{name:<10} {a:>18} {r:>20}  {s}")
    print("PASS" if all_ok else "FAIL")
    if not all_ok:
        raise CheckFailed("the forward pass does not match the reference (rows marked FAIL)")
    return 0
