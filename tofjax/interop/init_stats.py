"""tofjax's initialisation against the torch reference's, tensor by tensor, from statistics.

The reference's init is described by a stats file (`../shared/reference/init/ref_init_stats.json`):
every state-dict entry of `ToFormer()` under `torch.manual_seed(s)` for several seeds, with its
shape, mean, std (each the average over seeds), `std_of_std` (the seed-to-seed spread of the
std), min, max (averaged) and whether it is a constant (`value`). `compare_init` checks samples
of tofjax's init (several seeds, in torch names and layout: `torch_convert.to_torch_names`)
against it and accounts for every reference entry:

- constants (norm weights and biases, running statistics, layer scales, temperatures, DySPN's
  and DCNv4's zeros): every element equal to the reference's value;
- random tensors: the std within what sampling allows (the reference's seed-to-seed spread,
  floored at the spread of a std estimate of that many elements, std / sqrt(2 n)), the mean
  within its standard error, and the same family (uniform or normal: the ratio of the range
  to the std);
- one-element random tensors (the bias of a one-output conv), whose spread the file cannot
  give: every sample within torch's default bound 1 / sqrt(fan_in) of the sibling weight, and
  not equal across seeds;
- entries tofjax does not hold: BatchNorm's `num_batches_tracked` (a counter tofjax does not
  keep), CoordAtt registered a second time as `coordatt` (its statistics must equal those of
  `preConv.1`, the same tensors), and what the forward pass never uses
  (`torch_convert.is_known_unused`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Mapping, Sequence

import numpy as np

from tofjax.errors import InputError, MissingFileError
from tofjax.interop.torch_convert import is_known_unused

SIGMAS = 5.0  # how far from the reference a statistic may be, in its sampling spreads
TAIL_MIN_ELEMENTS = 1000  # below this the range of a normal draw varies too much to tell
TAIL_TOLERANCE = 0.2  # relative difference of (max - min) / (2 std) allowed (uniform 1.73, normal > 3)
ALIASES = {"encoder.branch3d_stage0.coordatt.": "encoder.branch3d_stage0.preConv.1."}


@dataclasses.dataclass(frozen=True)
class Row:
    """One reference entry: `status` "ok", "fail" or "not held" (with `why`)."""
    key: str
    status: str
    why: str


def load_stats(path: str) -> dict[str, dict]:
    """{torch key: stats dict} of a stats file (values stored as JSON objects or their repr)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"{path}: no such init stats file")
    try:
        with open(path, encoding="utf-8") as f:
            tensors = json.load(f)["tensors"]
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{path}: not an init stats file with a 'tensors' table ({exc})") from None
    out = {}
    for key, value in tensors.items():
        if isinstance(value, str):  # written as the repr of a dict
            value = json.loads(value.replace("'", '"').replace("None", "null")
                               .replace("True", "true").replace("False", "false"))
        out[key] = value
    return out


def is_constant(ref: dict) -> bool:
    """A constant across seeds: a one-element random tensor is "constant" within each seed, but
    its value (one seed's) then differs from the mean over seeds."""
    if not ref["constant"]:
        return False
    value, mean = float(ref["value"]), float(ref["mean"])
    return abs(value - mean) <= 1e-9 * max(1.0, abs(mean))


def _fan_in(shape: Sequence[int]) -> int:
    """torch's fan_in of a weight of this (torch-layout) shape."""
    return int(shape[1] * math.prod(shape[2:])) if len(shape) >= 2 else 0


def compare_init(stats: Mapping[str, dict], samples: Sequence[Mapping[str, np.ndarray]]) -> list[Row]:
    """Every reference entry of `stats` checked against tofjax's init `samples` (one
    {torch key: array} per seed). Keys tofjax has and the reference lacks fail too."""
    rows = []
    seeds = len(samples)
    for key, ref in stats.items():
        alias = next((key.replace(a, b, 1) for a, b in ALIASES.items() if key.startswith(a)), None)
        if key.endswith(".num_batches_tracked"):
            ok = is_constant(ref) and float(ref["value"]) == 0.0
            rows.append(Row(key, "not held" if ok else "fail",
                            "BatchNorm's batch counter (tofjax does not keep it; 0 at init)"))
        elif alias is not None:
            twin = stats.get(alias)
            same = twin is not None and all(twin[f] == ref[f] for f in ("shape", "mean", "std", "min", "max"))
            rows.append(Row(key, "not held" if same else "fail",
                            f"the same tensor as {alias}" if same else f"expected the statistics of {alias}"))
        elif key in samples[0]:
            rows.append(_compare_tensor(key, ref, [np.asarray(s[key], np.float64) for s in samples],
                                        stats, seeds))
        elif is_known_unused(key, stats):
            rows.append(Row(key, "not held", "never used by the reference's forward pass"))
        else:
            rows.append(Row(key, "fail", "no tofjax variable has this torch name"))
    for key in samples[0]:
        if key not in stats:
            rows.append(Row(key, "fail", "tofjax variable without a reference entry"))
    return rows


def _compare_tensor(key: str, ref: dict, values: list[np.ndarray], stats, seeds: int) -> Row:
    shape = tuple(ref["shape"])
    if values[0].shape != shape:
        return Row(key, "fail", f"shape {values[0].shape}, reference {shape}")
    n = max(1, math.prod(shape))
    if is_constant(ref):
        value = float(ref["value"])
        worst = max(float(np.max(np.abs(v - value))) for v in values)
        ok = worst <= 1e-6 * max(1.0, abs(value))
        return Row(key, "ok" if ok else "fail",
                   f"constant {value:g}" + ("" if ok else f"; tofjax differs by up to {worst:.3g}"))
    if n == 1:
        weight = stats.get(key.rsplit(".", 1)[0] + ".weight")
        if weight is None:
            return Row(key, "fail", "one-element random tensor without a sibling weight")
        bound = 1.0 / math.sqrt(_fan_in(weight["shape"]))
        drawn = [float(v.reshape(-1)[0]) for v in values]
        inside = all(abs(x) <= bound for x in drawn)
        varies = len(set(drawn)) == len(drawn)
        ok = inside and varies and abs(float(ref["value"])) <= bound
        return Row(key, "ok" if ok else "fail",
                   f"one draw per seed within +-{bound:.4g} (torch's default bias bound)"
                   + ("" if ok else f"; tofjax {drawn}"))
    stds = [float(np.std(v)) for v in values]
    std_t, mean_t = float(np.mean(stds)), float(np.mean([np.mean(v) for v in values]))
    std_r, mean_r = float(ref["std"]), float(ref["mean"])
    if std_t == 0.0:
        return Row(key, "fail", f"tofjax constant {float(values[0].reshape(-1)[0]):g}, reference random "
                                f"(std {std_r:.4g})")
    spread = max(float(ref["std_of_std"]), std_r / math.sqrt(2 * n))
    tol_std = SIGMAS * spread * math.sqrt(1 / seeds + 1 / 8)
    tol_mean = SIGMAS * std_r * math.sqrt(1 / (seeds * n) + 1 / (8 * n))
    problems = []
    if abs(std_t - std_r) > tol_std:
        problems.append(f"std {std_t:.4g} against {std_r:.4g} (x{std_t / std_r:.3g}, allowed +-{tol_std:.2g})")
    if abs(mean_t - mean_r) > tol_mean:
        problems.append(f"mean {mean_t:.4g} against {mean_r:.4g} (allowed +-{tol_mean:.2g})")
    if n >= TAIL_MIN_ELEMENTS:
        tail_t = float(np.mean([np.max(v) for v in values]) - np.mean([np.min(v) for v in values])) / (2 * std_t)
        tail_r = (float(ref["max"]) - float(ref["min"])) / (2 * std_r)
        if abs(tail_t - tail_r) > TAIL_TOLERANCE * tail_r:
            problems.append(f"range / std {tail_t:.3g} against {tail_r:.3g} (another distribution: "
                            "uniform ~1.73, normal 2.5-5)")
    return Row(key, "fail" if problems else "ok",
               "; ".join(problems) if problems else f"random, std {std_t:.4g} (reference {std_r:.4g})")
