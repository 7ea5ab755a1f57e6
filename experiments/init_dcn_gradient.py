"""Does the 3D branch get a gradient at step 0? DCNv4's modulation start under each init scheme.

The "flax" scheme zeroed DCNv4's offset_mask kernel, so with a zero modulation bias the DCNv4
output is constant, a train-mode BatchNorm turns it into zeros and nothing reaches the 3D branch;
it therefore started the modulation at 1/9. The reference's DCNv4 also zeroes its bias, but its
encoder's `_init_weights` re-draws the offset_mask kernel kaiming_normal(fan_out): the modulation
starts small and random. This measures, at the ablation sweep's cell size (batch 4, 48x64,
128 points, row F), the train-mode gradient at init of the 3D branch's parameters (before DCNv4:
preConv, EdgeConv, linear4) for both schemes with the modulation bias 0 and 1/9.

    python experiments/init_dcn_gradient.py [--seeds 0,1,2] [--out experiments/results/init_dcn_gradient.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from tofjax import cpu_flags
from tofjax.training import losses
from tofjax.models.toformer import ToFormer, example_batch, model_config

CASES = (("reference", 0.0), ("reference", 1 / 9), ("flax", 0.0), ("flax", 1 / 9))
BEFORE_DCN = ("preConv", "conv1", "conv2", "conv3", "linear4")


def _norm(tree) -> float:
    return float(jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default="experiments/results/init_dcn_gradient.json")
    args = p.parse_args(argv)
    cpu_flags.apply()
    batch = {k: jnp.asarray(v) for k, v in example_batch(4, 48, 64, 128).items()}
    weights = jnp.asarray((0.8, 0.16, 0.04), jnp.float32)
    model = ToFormer(model_config())  # the structure; every case has the same variables

    @jax.jit
    def grads_of(variables):
        def loss_fn(params):
            out, _ = model.apply({"params": params, "batch_stats": variables["batch_stats"]}, batch,
                                 train=True, mutable=["batch_stats"])
            return losses.multiscale_loss(out, batch["gt"], weights, 40.0, 1.0, 1.0)[0]
        return jax.grad(loss_fn)(variables["params"])

    rows = []
    for scheme, modulation in CASES:
        cfg = model_config()
        cfg.init, cfg.dcn_modulation_init = scheme, modulation
        init = jax.jit(lambda key, cfg=cfg: ToFormer(cfg).init({"params": key}, batch))
        for seed in (int(s) for s in args.seeds.split(",")):
            variables = init(jax.random.PRNGKey(seed))
            g = grads_of(variables)
            branch = g["encoder"]["branch3d_stage0"]
            before = {k: v for k, v in branch.items() if k.split(".")[0] in BEFORE_DCN}
            om_bias = np.asarray(variables["params"]["encoder"]["branch3d_stage0"]["dcn5.0"]["offset_mask"]["bias"])
            om = variables["params"]["encoder"]["branch3d_stage0"]["dcn5.0"]["offset_mask"]["kernel"]
            rows.append({"init": scheme, "dcn_modulation_init": modulation, "seed": seed,
                         "grad_norm_3d_before_dcn": _norm(before), "grad_norm_total": _norm(g),
                         "offset_mask_kernel_std": float(jnp.std(om)),
                         "modulation_bias": float(om_bias[18])})
            print(json.dumps(rows[-1]))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump({"what": __doc__.splitlines()[0], "size": "batch 4, 48x64, 128 points, row F",
                   "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
