"""Training machinery with stand-in model and loader: determinism, exact resume, non-finite
handling, the schedule, and 4 fake devices == 1 device on the same global batch."""

import os
import subprocess
import sys

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import xla_flags_with_devices
from standin import REPO, TinyNet, loader_fn_for, make_records, tiny_config
from tofjax.training import train
from tofjax import errors
from tofjax.logging_utils import read_jsonl

HERE = os.path.dirname(os.path.abspath(__file__))


def _run_subprocess(workdir, steps, env_extra=None, **overrides):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([REPO, HERE]), **(env_extra or {})}
    args = [sys.executable, os.path.join(HERE, "standin.py"), str(workdir), str(steps)]
    args += [f"{k}={v!r}" for k, v in overrides.items()]
    subprocess.run(args, check=True, env=env, cwd=REPO, capture_output=True, timeout=300)


def _losses(workdir):
    return {r["step"]: r["loss"] for r in read_jsonl(os.path.join(workdir, "train.jsonl"))}


def _train(workdir, steps, records=None, **overrides):
    cfg = tiny_config(num_train_steps=steps, **overrides)
    records = records or make_records(8, 16, 24, 8)
    return train.train_and_evaluate(cfg, str(workdir), model=TinyNet(), progress=False,
                                    loader_fn=loader_fn_for(records))


def test_same_seed_same_losses_and_exact_resume(tmp_path):
    _train(tmp_path / "straight", 6)
    straight = _losses(tmp_path / "straight")
    assert sorted(straight) == [1, 2, 3, 4, 5, 6]
    _train(tmp_path / "resumed", 3)
    # "process stopped": the second half runs in a fresh interpreter from the checkpoint alone.
    _run_subprocess(tmp_path / "resumed", 6)
    resumed = _losses(tmp_path / "resumed")
    assert sorted(resumed) == [1, 2, 3, 4, 5, 6]
    for step in range(1, 7):
        assert resumed[step] == straight[step], (step, resumed[step], straight[step])  # bit for bit
    assert len(set(straight.values())) > 1  # it actually trains


def test_the_train_step_compiled_alongside_the_init_is_the_one_the_loop_runs(tmp_path, caplog):
    """CompiledAhead's abstract arguments match the loop's first call: one compile only."""
    import logging

    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax._src.dispatch"):
            _train(tmp_path / "run", 2)
    finally:
        jax.config.update("jax_log_compiles", False)
    compiles = [r.getMessage() for r in caplog.records if "compilation of jit(train_step)" in r.getMessage()]
    assert len(compiles) == 1, compiles


def test_fast_compile_reaches_the_train_steps_compile_and_trains_alike(tmp_path, monkeypatch):
    from tofjax import cpu_flags

    assert cpu_flags.fast_compile_options(False, "cpu") is None
    assert cpu_flags.fast_compile_options(True, "gpu") is None
    _train(tmp_path / "default", 3)
    _train(tmp_path / "fast", 3, fast_compile=True)
    default, fast = _losses(tmp_path / "default"), _losses(tmp_path / "fast")
    assert sorted(fast) == [1, 2, 3]
    for step in default:  # another compilation of the same step: equal to rounding
        assert fast[step] == pytest.approx(default[step], rel=1e-4), (step, fast[step], default[step])
    # The options are the ones XLA compiles the step with (it refuses one it does not know).
    monkeypatch.setattr(cpu_flags, "FAST_COMPILE_OPTIONS", {"xla_no_such_option_tofjax": True})
    with pytest.raises(Exception, match="xla_no_such_option_tofjax"):
        _train(tmp_path / "unknown", 1, fast_compile=True)


def test_nonfinite_step_is_skipped_or_stops(tmp_path):
    records = make_records(4, 16, 24, 8, nan_sample=1)  # every batch of 4 holds the NaN sample
    state = _train(tmp_path / "skip", 2, records=records)
    rows = read_jsonl(os.path.join(tmp_path / "skip", "train.jsonl"))
    assert [r["finite"] for r in rows] == [0.0, 0.0] and rows[-1]["skipped_steps"] == 2
    init = train.create_train_state(jax.random.split(jax.random.PRNGKey(0))[0],
                                    tiny_config(), TinyNet(), 2)
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), state.params, init.params)
    assert all(jax.tree.leaves(same)) and int(state.step) == 2
    same_opt = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), state.opt_state, init.opt_state)
    assert all(jax.tree.leaves(same_opt))  # moments and counts untouched by the skipped steps
    lr0 = float(train.learning_rate_fn(tiny_config(), 2)(0))
    assert [r["lr"] for r in rows] == pytest.approx([lr0, lr0])  # the rate applied, not step's
    with pytest.raises(errors.NonFiniteError, match="step 1: non-finite"):
        _train(tmp_path / "stop", 2, records=records, on_nonfinite="stop")


def test_flat_optimizer_steps_equal_optax_per_tensor():
    """TrainState's AdamW on the flat parameter vector = optax's AdamW on the tree, per element, to
    the 2 ulp (of the operands) by which XLA's vectorised and scalar loops may round (per-tensor
    optax jitted and eager differ by as much)."""
    import optax

    rng = np.random.default_rng(0)
    params = {"conv": {"kernel": rng.normal(size=(3, 3, 4, 8)).astype(np.float32),
                       "bias": rng.normal(size=(8,)).astype(np.float32)},
              "dense": {"kernel": rng.normal(size=(8, 5)).astype(np.float32)}, "scale": np.float32([1e-6])}
    cfg = tiny_config()
    tx = train.make_optimizer(cfg, 4)
    state = train.TrainState.create(apply_fn=None, params=params, tx=tx)
    assert jax.tree.structure(state.opt_state[0].mu) == jax.tree.structure(jnp.zeros(1))  # one vector
    ref_params, ref_opt = params, tx.init(params)
    flat = lambda tree: jax.flatten_util.ravel_pytree(tree)[0]  # noqa: E731
    step_fn = jax.jit(lambda s, g: s.apply_gradients(grads=g))
    for step in range(5):  # through the warm-up: the learning rate changes every step
        grads = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32) * 10.0 ** (step - 2), params)
        # Both from the same state each step, so rounding differences cannot compound.
        adam = ref_opt[0]._replace(mu=flat(ref_opt[0].mu), nu=flat(ref_opt[0].nu))
        state = step_fn(state.replace(params=ref_params, opt_state=(adam,) + tuple(ref_opt[1:])), grads)
        updates, ref_opt = jax.jit(tx.update)(grads, ref_opt, ref_params)
        old, ref_params = ref_params, optax.apply_updates(ref_params, updates)
        # p - lr * u rounds to half an ulp of its operands, not of a small (cancelled) result.
        close = jax.tree.map(lambda a, b, p, u: bool(np.all(np.abs(np.asarray(a) - np.asarray(b))
                                                            <= 2 * np.spacing(np.abs(p) + np.abs(np.asarray(u))))),
                             state.params, ref_params, old, updates)
        assert all(jax.tree.leaves(close)), (step, close)
        assert _ulps(state.opt_state[0].mu, flat(ref_opt[0].mu)) <= 2, step
        assert _ulps(state.opt_state[0].nu, flat(ref_opt[0].nu)) <= 2, step
        assert int(state.opt_state[0].count) == int(ref_opt[0].count) == step + 1


def _ulps(a, b) -> int:
    """Largest distance in units of the last place between two float32 arrays of equal sign."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    assert (np.sign(a) == np.sign(b)).all()
    return int(np.abs(a.view(np.int32).astype(np.int64) - b.view(np.int32)).max())


def test_learning_rate_schedule_is_the_references():
    # torch reference, S = 4 warm-up batches: lr * cnt / (S + 1) for cnt = 1..4, then MultiStepLR
    # keeps the last warm-up value lr * 4 / 5 and halves it after epochs 2 and 3.
    cfg = tiny_config()
    cfg.optim.learning_rate, cfg.optim.warmup_epochs, cfg.optim.decay_epochs = 1.0, 1.0, (2, 3)
    assert cfg.optim.schedule == "reference"
    lr = train.learning_rate_fn(cfg, steps_per_epoch=4)
    got = [float(lr(s)) for s in range(14)]
    np.testing.assert_allclose(got[:6], [0.2, 0.4, 0.6, 0.8, 0.8, 0.8], rtol=1e-6)
    np.testing.assert_allclose(got[7:9], [0.8, 0.4], rtol=1e-6)  # halved from epoch 3 (step 8)
    np.testing.assert_allclose(got[12:], [0.2, 0.2], rtol=1e-6)
    # The fixture's first step: lr 1.5e-4 / (100 + 1).
    cfg.optim.learning_rate = 1.5e-4
    assert float(train.learning_rate_fn(cfg, 100)(0)) == pytest.approx(1.4851485e-6, rel=1e-6)


def test_learning_rate_schedule_linear_warmup():
    cfg = tiny_config()
    cfg.optim.learning_rate, cfg.optim.warmup_epochs, cfg.optim.decay_epochs = 1.0, 1.0, (2, 3)
    cfg.optim.schedule = "linear_warmup"
    lr = train.learning_rate_fn(cfg, steps_per_epoch=4)
    got = [float(lr(s)) for s in range(14)]
    np.testing.assert_allclose(got[:5], [0.25, 0.5, 0.75, 1.0, 1.0])
    np.testing.assert_allclose(got[7:9], [1.0, 0.5])
    np.testing.assert_allclose(got[12:], [0.25, 0.25])
    cfg.optim.schedule = "cosine"
    with pytest.raises(ValueError, match="optim.schedule"):
        train.learning_rate_fn(cfg, 4)


def test_four_fake_devices_match_one(tmp_path):
    _train(tmp_path / "one", 2, checkpoint_every_steps=100)
    _run_subprocess(tmp_path / "four", 2, env_extra={"XLA_FLAGS": xla_flags_with_devices(4)},
                    checkpoint_every_steps=100)
    with open(tmp_path / "four" / "device_count.txt") as f:
        assert f.read() == "4"
    one, four = _losses(tmp_path / "one"), _losses(tmp_path / "four")
    assert sorted(one) == sorted(four) == [1, 2]
    # Step 2 depends on step 1's update and BN statistics, so it checks the cross-device means too.
    np.testing.assert_allclose([four[1], four[2]], [one[1], one[2]], rtol=1e-5)


@pytest.mark.parametrize("name,arg", [("laser_tof", None), ("nyu", None), ("synthetic_demo", None),
                                      ("ablation", "A"), ("ablation", "F"), ("ablation", "F_sparse_to_dense")])
def test_configs_load_and_match_the_paper(name, arg):
    from standin import load_config

    c = load_config(name, arg)
    assert c.data.height % 16 == 0 and c.data.width % 16 == 0 and c.model.knn_k == 20
    if name == "laser_tof":
        assert (c.data.height, c.data.width, c.data.num_points, c.batch_size, c.num_epochs) == (480, 640, 2000, 12, 80)
        assert (c.optim.learning_rate, c.optim.weight_decay, tuple(c.optim.decay_epochs)) == (1.5e-4, 0.01, (28, 36, 48, 60, 72))
    if name == "ablation":
        from tofjax.models.toformer import ABLATION_ROWS

        assert all(c.model[k] == v for k, v in ABLATION_ROWS[arg].items())


def test_resumed_log_drops_rows_after_the_checkpoint(tmp_path):
    from tofjax.logging_utils import MetricWriter

    with MetricWriter(str(tmp_path), "train", tensorboard=False) as w:
        for step in range(1, 6):
            w.write_scalars(step, {"loss": float(step)})
    # The process died after logging step 5; the last checkpoint was step 3.
    with MetricWriter(str(tmp_path), "train", tensorboard=False, resume_step=3) as w:
        w.write_scalars(4, {"loss": 40.0})
    rows = read_jsonl(os.path.join(tmp_path, "train.jsonl"))
    assert [(r["step"], r["loss"]) for r in rows] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]


def test_tensorboard_events_survive_kill_9(tmp_path):
    code = ("import os, signal\n"
            "from tofjax.logging_utils import MetricWriter\n"
            f"w = MetricWriter({str(tmp_path)!r}, 'train')\n"
            "w.write_scalars(1, {'loss_from_step_one': 0.5})\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": REPO},
                          capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    events = [os.path.join(tmp_path, "tb", "train", f) for f in os.listdir(tmp_path / "tb" / "train")]
    assert len(events) == 1 and b"loss_from_step_one" in open(events[0], "rb").read()
    assert read_jsonl(os.path.join(tmp_path, "train.jsonl"))[0]["loss_from_step_one"] == 0.5


def test_first_step_says_it_compiles_and_quiets_the_xla_alarm(tmp_path, capsys, monkeypatch):
    from tofjax import logging_utils

    levels = []
    monkeypatch.setattr(logging_utils, "_set_xla_min_log_level", levels.append)
    _train(tmp_path, 2)
    err = capsys.readouterr().err
    assert err.count("tofjax: compiling the train step") == 1 and "for next time" in err
    assert err.count("tofjax: compiling the model's initialisation") == 1
    # XLA's C++ log muted to FATAL while compiling only (init, then the first step), then back
    # to the environment's level each time.
    env_level = int(os.environ.get("TF_CPP_MIN_LOG_LEVEL", "0") or 0)
    assert levels == [3, env_level, 3, env_level]


def test_compilation_cache_is_on_by_default(tmp_path):
    from tofjax.commands.common import compilation_cache_dir

    home = {"HOME": str(tmp_path)}
    assert compilation_cache_dir({**home}) == os.path.join(str(tmp_path), ".cache", "tofjax", "xla")
    assert compilation_cache_dir({**home, "TOFJAX_COMPILATION_CACHE": "off"}) is None
    assert compilation_cache_dir({**home, "TOFJAX_COMPILATION_CACHE": "/x/y"}) == "/x/y"
    assert compilation_cache_dir({**home, "JAX_COMPILATION_CACHE_DIR": "/set", "TOFJAX_COMPILATION_CACHE": "off"}) \
        == "/set"
    # Through a command's parser, in a fresh process without the tests' cache setting.
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(HOME=str(tmp_path), PYTHONPATH=REPO, XDG_CACHE_HOME="")
    code = ("from tofjax.commands import common\n"
            "common.parse('tofjax x', [], lambda fv: None)\n"
            "import jax\nprint(jax.config.jax_compilation_cache_dir)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == os.path.join(str(tmp_path), ".cache", "tofjax", "xla"), out.stderr


def test_paper_recipe_switches_at_the_right_global_steps(tmp_path):
    """The paper's 80-epoch recipe with one step per epoch: the log shows the multi-scale loss
    weights switch after epochs 60 and 75 and the rate halve after epochs 28, 36, 48, 60, 72."""
    from standin import load_config

    paper = load_config("laser_tof")
    cfg = tiny_config(num_train_steps=80, steps_per_epoch=1, num_epochs=80, log_every_steps=1,
                      checkpoint_every_steps=1000)
    cfg.optim = paper.optim
    cfg.loss.scale_weights = paper.loss.scale_weights
    train.train_and_evaluate(cfg, str(tmp_path), model=TinyNet(), progress=False,
                             loader_fn=loader_fn_for(make_records(4, 16, 24, 8)))
    rows = {r["step"]: r for r in read_jsonl(os.path.join(tmp_path, "train.jsonl"))}
    assert sorted(rows) == list(range(1, 81)) and all(r["finite"] for r in rows.values())
    weights = {s: (r["w_full"], r["w_half"], r["w_quarter"]) for s, r in rows.items()}
    assert {weights[s] for s in range(1, 61)} == {(0.8, 0.16, 0.04)}
    assert {weights[s] for s in range(61, 76)} == {(0.9, 0.08, 0.02)}
    assert {weights[s] for s in range(76, 81)} == {(1.0, 0.0, 0.0)}
    # Warm-up is the first epoch (one step): lr * 1 / 2, kept, then halved from epochs 29, 37, ...
    base = 1.5e-4 * 1 / 2
    expected = {s: base * 0.5 ** sum(s > e for e in (28, 36, 48, 60, 72)) for s in range(1, 81)}
    np.testing.assert_allclose([rows[s]["lr"] for s in range(1, 81)],
                               [expected[s] for s in range(1, 81)], rtol=1e-6)
    assert rows[28]["lr"] == pytest.approx(base) and rows[29]["lr"] == pytest.approx(base / 2)
    assert rows[73]["lr"] == pytest.approx(base / 32)


def test_validation_needs_the_evaluator_handed_in(tmp_path):
    """Training sits below evaluation: with validation on, the caller passes the evaluator, and
    without one the run stops before writing anything."""
    cfg = tiny_config(num_train_steps=2, eval_every_epochs=1)
    with pytest.raises(errors.ConfigError, match="config.eval_every_epochs=1: validating needs an evaluator"):
        train.train_and_evaluate(cfg, str(tmp_path / "run"), model=TinyNet(), progress=False,
                                 loader_fn=loader_fn_for(make_records(8, 16, 24, 8)))
    assert not (tmp_path / "run").exists()


def test_the_moving_average_of_the_weights_follows_its_recursion_and_changes_no_trained_weight(tmp_path):
    """config.ema_decay: the average is e + (1 - d_t) (x_t - e), d_t = min(decay, (1 + t) / (10 + t)),
    over the weights and BatchNorm statistics after each step t, from the initial ones; training
    itself is the same as without it, bit for bit; and it is saved and restored with the state."""
    from tofjax.training import checkpointing

    decay, steps = 0.6, 4
    with_ema = _train(tmp_path / "ema", steps, ema_decay=decay, checkpoint_every_steps=1, keep_checkpoints=10)
    plain = _train(tmp_path / "plain", steps)
    assert plain.ema is None
    jax.tree.map(np.testing.assert_array_equal, (with_ema.params, with_ema.batch_stats),
                 (plain.params, plain.batch_stats))
    cfg = tiny_config(num_train_steps=steps, ema_decay=decay)
    init = train.create_train_state(train.run_keys(cfg)[0], cfg, TinyNet(), 2)
    target = {"params": init.params, "batch_stats": init.batch_stats}
    expected = jax.tree.map(lambda x: np.asarray(x, np.float64), target)
    for t in range(1, steps + 1):
        x = checkpointing.restore_variables(str(tmp_path / "ema"), t, target)
        d = min(decay, (1 + t) / (10 + t))
        expected = jax.tree.map(lambda e, v: e + (1 - d) * (np.asarray(v, np.float64) - e), expected, x)
    got = checkpointing.restore_variables(str(tmp_path / "ema"), steps, {"ema": target})["ema"]
    jax.tree.map(lambda g, e: np.testing.assert_allclose(g, e, rtol=1e-5, atol=1e-7), got, expected)
    jax.tree.map(lambda g, e: np.testing.assert_array_equal(g, e), got,
                 {"params": with_ema.ema["params"], "batch_stats": with_ema.ema["batch_stats"]})
    assert not np.allclose(got["params"]["Conv_0"]["kernel"], with_ema.params["Conv_0"]["kernel"])
    with pytest.raises(errors.ConfigError, match=r"config.ema_decay=1.0: use 0 \(off\) or a decay in \(0, 1\)"):
        train.create_train_state(train.run_keys(cfg)[0], tiny_config(ema_decay=1.0), TinyNet(), 2)


def test_scoring_the_average_of_a_run_trained_without_one_is_one_line(tmp_path):
    from tofjax import inference

    _train(tmp_path / "plain", 1)
    with pytest.raises(errors.CheckpointError, match="trained without a moving average of its weights"):
        inference.load_checkpoint(str(tmp_path / "plain"), weights="ema")
    with pytest.raises(errors.CheckpointError, match="weights='swa': use one of model, ema"):
        inference.load_checkpoint(str(tmp_path / "plain"), weights="swa")
