"""model.init: tofjax's initialisation against the torch reference's, tensor by tensor
(../shared/reference/init/ref_init_stats.json), and the initialisers' fans and bounds."""

import collections
import math

import jax
import numpy as np
import pytest

from tofjax.interop.init_stats import compare_init, load_stats
from tofjax.interop.torch_convert import to_torch_names
from tofjax.models import batched_init, initializers
from tofjax.models.toformer import ToFormer, example_batch, model_config

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def ref_stats(shared_dir):
    return load_stats(str(shared_dir / "reference" / "init" / "ref_init_stats.json"))


def init_samples(**overrides) -> list[dict]:
    """tofjax's init for SEEDS in torch names and layout (one jitted init, the smallest input:
    parameters do not depend on the image size)."""
    cfg = model_config()
    cfg.update(overrides)
    model = ToFormer(cfg)
    init = batched_init.jitted_init(model)  # jax.jit(model.init)'s values, compiled faster (test_batched_init)
    out = []
    for seed in SEEDS:
        variables = init(jax.random.PRNGKey(seed), example_batch(1, 16, 16, 32))
        out.append({**to_torch_names(variables["params"]),
                    **to_torch_names(variables["batch_stats"], "batch_stats")})
    return out


def test_reference_init_draws_every_tensor_as_the_reference(ref_stats):
    rows = compare_init(ref_stats, init_samples())
    failures = [f"{r.key}: {r.why}" for r in rows if r.status == "fail"]
    assert not failures, "\n".join(failures)
    counts = collections.Counter(r.status for r in rows)
    # 509 tensors compared; the other 128 reference entries are accounted for by name.
    assert counts == {"ok": 509, "not held": 128}
    assert len(rows) == len(ref_stats)
    why = collections.Counter(r.why.split(" (")[0].split(" as ")[0] for r in rows if r.status == "not held")
    # The 67 entries without a tofjax name are 10 aliases (encoder.branch3d_stage0.coordatt.* is
    # preConv.1.*) and 57 the forward pass never uses (decoder.dec2.*, the DilatedConv LayerNorms,
    # dyspn.w / b / alpha); the other 61 are BatchNorm counters outside those.
    assert why == {"BatchNorm's batch counter": 61, "the same tensor": 10,
                   "never used by the reference's forward pass": 57}


def test_the_flax_scheme_is_not_the_reference(ref_stats):
    """tofjax's earlier init (the scheme every committed trained number used) fails the check."""
    rows = {r.key: r for r in compare_init(ref_stats, init_samples(init="flax", dcn_modulation_init=1 / 9))}
    failed = {k for k, r in rows.items() if r.status == "fail"}
    assert len(failed) > 200
    for key in ("encoder.stages.0.3.gamma_xca", "encoder.stages.0.0.pwconv2.weight",
                "encoder.stages.0.0.pwconv1.bias", "encoder.rgbd_fusion2.0.ca.fc.0.weight",
                "encoder.branch3d_stage0.dcn5.0.offset_mask.weight", "decoder.dec3.0.0.weight",
                "decoder.dep_dec0.0.bias"):
        assert key in failed, (key, rows[key])


def _torch_fans(torch_shape):
    """torch.nn.init._calculate_fan_in_and_fan_out, written out."""
    receptive = 1
    for d in torch_shape[2:]:
        receptive *= d
    return torch_shape[1] * receptive, torch_shape[0] * receptive


@pytest.mark.parametrize("layout, flax_shape, torch_shape", [
    ("conv", (3, 3, 24, 40), (40, 24, 3, 3)),
    ("dense", (96, 576), (576, 96)),
    ("depthwise", (3, 3, 96), (96, 1, 3, 3)),
    ("transposed", (3, 3, 160, 48), (160, 48, 3, 3)),
])
def test_initializers_use_torch_fans(layout, flax_shape, torch_shape):
    fan_in, fan_out = _torch_fans(torch_shape)
    key = jax.random.PRNGKey(0)
    normal = np.asarray(initializers.kaiming_normal_fan_out(layout)(key, flax_shape))
    assert normal.std() == pytest.approx(math.sqrt(2 / fan_out), rel=0.05)
    assert np.abs(normal).max() > 2.5 * normal.std()  # not truncated
    uniform = np.asarray(initializers.torch_default_kernel(layout)(key, flax_shape))
    bound = 1 / math.sqrt(fan_in)
    assert np.abs(uniform).max() <= bound and np.abs(uniform).max() > 0.95 * bound


def test_torch_default_bias_bound_and_dcn_modulation():
    bias = np.asarray(initializers.torch_default_bias(64 * 9)(jax.random.PRNGKey(1), (4096,)))
    assert np.abs(bias).max() <= 1 / 24 and np.abs(bias).max() > 0.99 / 24
    om = np.asarray(initializers.dcn_offset_mask_bias(4, 0.5)(None, (112,)))
    expected = np.zeros(112)
    for g in range(4):
        expected[g * 27 + 18:g * 27 + 27] = 0.5
    np.testing.assert_array_equal(om, expected)


def test_unknown_scheme_is_a_config_error():
    cfg = model_config()
    cfg.init = "xavier"
    with pytest.raises(ValueError, match="model.init='xavier'"):
        ToFormer(cfg).init(jax.random.PRNGKey(0), example_batch(1, 16, 16, 32))
