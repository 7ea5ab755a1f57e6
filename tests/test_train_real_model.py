"""The real ToFormer through tofjax's own jitted train step (the stand-ins cover the loop)."""

from __future__ import annotations

import jax
import numpy as np

from standin import load_config
from tofjax import parallel
from tofjax.training import train
from tofjax.models import toformer
from tofjax.models.toformer import example_batch


def test_train_step_is_finite_at_64x96_batch_1():
    """Regression: with jnp.max in the CBAM pools every step here was non-finite under jit
    (a 0/0 in the max's gradient, see tofjax.ops.reduce) and `tofjax train` skipped them all."""
    config = load_config("laser_tof")
    config.data.height, config.data.width, config.data.num_points = 64, 96, 256
    config.batch_size = 1
    model = toformer.build_model(config)
    mesh = parallel.make_mesh()
    state = parallel.replicate(train.create_train_state(jax.random.PRNGKey(0), config, model, 10), mesh)
    step = train.make_train_step(model, config, 10, mesh)
    weights = jax.numpy.asarray([0.8, 0.16, 0.04])
    for i in range(2):
        batch = parallel.shard_batch(example_batch(1, 64, 96, 256, seed=i), mesh)
        state, metrics = step(state, batch, weights, jax.random.PRNGKey(i))
        metrics = jax.device_get(metrics)
        assert bool(metrics["finite"]), f"step {i + 1}: loss {metrics['loss']}"
        assert np.isfinite(metrics["grad_norm"]) and metrics["grad_norm"] > 0
