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

from tofjax.errors import CheckFailed, UsageError
from tofjax.commands.common import one_line_errors, parse, require
from tofjax.interop.parity import KNN_KEYS, TENSORS, compare, io_to_batch, knn_agreement, load_io, run_model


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
    flags.DEFINE_enum("compute_dtype", "float32", ["float32", "bfloat16"],
                      "forward pass: the model's compute_dtype (bfloat16: mixed precision; pass "
                      "tolerances that fit it, e.g. --atol 0.05 --pred_atol 0.1)", flag_values=fv)
    flags.DEFINE_bool("all_tensors", False,
                      "--train_step: print every tensor's verdict, not only the failures", flag_values=fv)


@one_line_errors("tofjax parity")
def main(argv: list[str]) -> int:
    args = parse("tofjax parity", argv, _define, doc=__doc__)
    require(args, "state_dict", "io")
    if args.train_step is not None:
        if args.compute_dtype != "float32":
            raise UsageError("--compute_dtype: the training-step check is float32 only")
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
    cfg.compute_dtype = args.compute_dtype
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
    precision = "" if args.compute_dtype == "float32" else f", compute_dtype {args.compute_dtype}"
    print(f"parity ({mode}{precision}): {args.state_dict} on {args.io}")
    print(f"{'tensor':<10} {'max abs diff':>18} {'max rel diff':>20}  result")
    for name, a, r, s in rows:
        print(f"{name:<10} {a:>18} {r:>20}  {s}")
    print("PASS" if all_ok else "FAIL")
    if not all_ok:
        raise CheckFailed("the forward pass does not match the reference (rows marked FAIL)")
    return 0
