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


def test_host_report_names_the_cpu_and_what_xla_may_use(tmp_path):
    zen3 = tmp_path / "cpuinfo"
    zen3.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\n"
                    "model name\t: AMD EPYC 7763 64-Core Processor\n"
                    "flags\t\t: fpu sse4_2 avx avx2 fma bmi2\n\nprocessor\t: 1\nflags\t\t: other\n")
    line = cpu_flags.host_report({"XLA_FLAGS": ""}, str(zen3))
    assert line.startswith("AMD EPYC 7763 64-Core Processor (AuthenticAMD family 25 model 1)")
    assert "vector ISA: sse4_2 avx avx2 fma;" in line and "XLA may use: SSE4_2, AVX, AVX2 (no" in line
    capped = cpu_flags.host_report({"XLA_FLAGS": "--foo --xla_cpu_max_isa=AVX"}, str(zen3))
    assert "XLA may use: SSE4_2, AVX (--xla_cpu_max_isa=AVX)" in capped
    assert "unknown CPU" in cpu_flags.host_report({}, str(tmp_path / "missing"))
