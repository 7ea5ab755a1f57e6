"""Data parallelism with the real ToFormer: one train step on 4 fake CPU devices equals the same
step on 1 device for the same global batch (loss, gradient norm, BatchNorm running statistics
of every layer, masked EdgeConv ones included, and the updated parameters)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
from standin import load_config
from tofjax import parallel
from tofjax.training import train
from tofjax.models import toformer
from tofjax.models.toformer import example_batch

assert jax.device_count() == 4
config = load_config("laser_tof")
config.data.height, config.data.width, config.data.num_points = 32, 48, 64
config.batch_size = 4
# Scaled point features: with the raw pixel offsets the first kNN has float32 ties (README,
# "Parity") that the two summation orders of the stem's BatchNorm break differently (6 of 5120
# neighbour indices here), and the reference init carries such swaps to the loss (3e-4). This test
# is about the data-parallel step, not about ties.
config.model.point_features = "scaled"
model = toformer.build_model(config)
# On the host: the step donates its state, which may alias the arrays it was put from.
init = jax.device_get(train.create_train_state(jax.random.PRNGKey(0), config, model, 10))
batch = example_batch(4, 32, 48, 64, seed=1, valid_points=50)  # padding points too
weights = jax.numpy.asarray([0.8, 0.16, 0.04])
results = {}
for n in (1, 4):
    mesh = jax.make_mesh((n,), ("data",), axis_types=(jax.sharding.AxisType.Auto,),
                         devices=jax.devices()[:n])
    state = parallel.replicate(init, mesh)
    step = train.make_train_step(model, config, 10, mesh)
    state, m = step(state, parallel.shard_batch(batch, mesh), weights, jax.random.PRNGKey(3))
    results[n] = jax.device_get((m["loss"], m["grad_norm"], state.batch_stats, state.params))
def worst(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return max(float(np.abs(x - y).max() / max(1.0, np.abs(y).max())) for x, y in zip(la, lb))
(l1, g1, s1, p1), (l4, g4, s4, p4) = results[1], results[4]
moved = max(float(np.abs(x - y).max()) for x, y in zip(jax.tree.leaves(p4), jax.tree.leaves(p1)))
print(json.dumps({"loss_1": float(l1), "loss_4": float(l4), "grad_norm_1": float(g1),
                  "grad_norm_4": float(g4), "stats": worst(s4, s1), "params_abs": moved,
                  "lr": float(train.learning_rate_fn(config, 10)(0)),
                  "n_stats": len(jax.tree.leaves(s1))}))
"""


def test_four_devices_equal_one_with_the_real_model():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "PYTHONPATH": REPO}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, os.path.join(REPO, "tests")], env=env,
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["n_stats"] > 100  # every BatchNorm's mean and var
    assert abs(r["loss_4"] - r["loss_1"]) <= 1e-5 * abs(r["loss_1"])
    assert abs(r["grad_norm_4"] - r["grad_norm_1"]) <= 1e-5 * r["grad_norm_1"]
    assert r["stats"] < 1e-5, r
    # AdamW's first step moves each weight by ~lr * sign(g): where g is float32 noise around 0
    # the two summation orders may pick opposite signs (the reference fixture's own rule).
    assert r["params_abs"] <= 2 * r["lr"] + 1e-6, r
