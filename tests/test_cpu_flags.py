"""tofjax.cpu_flags: the XLA:CPU defaults are added, never override the user, and stay off
outside the jaxlib releases they were measured on."""

from __future__ import annotations

from tofjax import cpu_flags

FLAG = "xla_cpu_experimental_ynn_fusion_type"
MEASURED = cpu_flags.MEASURED_JAXLIB[0]


def test_defaults_are_added_to_the_users_flags():
    out = cpu_flags.with_defaults("--xla_cpu_enable_fast_math=false", MEASURED)
    defaults = [f"--{name}={value}" for name, value in cpu_flags.DEFAULT_FLAGS.items()]
    assert out.split() == ["--xla_cpu_enable_fast_math=false"] + defaults
    assert cpu_flags.with_defaults("", MEASURED).split() == defaults


def test_a_flag_the_user_set_keeps_its_value():
    mine = f"--{FLAG}=individual_dot"
    out = cpu_flags.with_defaults(mine, MEASURED).split()
    assert out[0] == mine and not any(item.startswith(f"--{FLAG}=") for item in out[1:])


def test_other_jaxlib_releases_get_nothing():
    assert cpu_flags.with_defaults("", cpu_flags.MEASURED_JAXLIB[1]) == ""
    assert cpu_flags.with_defaults("", (0, 4)) == ""
    assert cpu_flags.with_defaults("--a=1", None) == "--a=1"


def test_apply_and_the_off_switch(monkeypatch):
    monkeypatch.setattr(cpu_flags, "_jaxlib_version", lambda: MEASURED)
    env = {"XLA_FLAGS": "--b=2"}
    assert cpu_flags.apply(env) == env["XLA_FLAGS"]
    assert env["XLA_FLAGS"].startswith("--b=2 ") and f"--{FLAG}=-individual_convolution" in env["XLA_FLAGS"]
    assert cpu_flags.apply(env) == env["XLA_FLAGS"]  # idempotent
    off = {cpu_flags.OFF_SWITCH: "0"}
    assert cpu_flags.apply(off) == "" and "XLA_FLAGS" not in off



def test_malloc_tuning_applies_on_glibc():
    import platform

    from tofjax import cpu_flags

    assert cpu_flags.tune_malloc() == (platform.libc_ver()[0] == "glibc")
