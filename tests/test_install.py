"""A non-editable install (a wheel, as `pip install .` builds it) finds its configs and runs the
demo from outside the repository: nothing reads files relative to a source checkout."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The demo test's tiny size (tests/test_cli.py), so the persistent compilation cache serves both.
TINY = ["--config.data.height=32", "--config.data.width=48", "--config.data.num_points=64",
        "--config.batch_size=2", "--config.eval_batch_size=2", "--config.eval_max_batches=1"]


@pytest.mark.slow
def test_wheel_install_runs_the_demo(tmp_path):
    wheels, site, run = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    # As `pip install .` builds it: an isolated build with pyproject's build requirements.
    subprocess.run(pip + ["wheel", "--no-deps", "-w", str(wheels), REPO], check=True, timeout=600)
    (wheel,) = glob.glob(str(wheels / "tofjax-*.whl"))
    subprocess.run(pip + ["install", "--no-deps", "--target", str(site), wheel], check=True, timeout=300)
    run.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "JAX_PLATFORMS": "cpu"}
    where = subprocess.run([sys.executable, "-c", "import tofjax; print(tofjax.__file__)"], env=env, cwd=run,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(str(site)), where  # the installed copy, not the checkout
    out = subprocess.run([sys.executable, "-m", "tofjax", "demo", "--workdir", str(run / "demo"), "--sequences", "3",
                          "--frames", "2", "--steps", "1", "--num_panels", "1", "--progress=false"] + TINY,
                         env=env, cwd=run, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert os.path.isfile(run / "demo" / "report" / "README.md")
    # A packaged config by name, as an installed user would give it.
    shown = subprocess.run([sys.executable, "-m", "tofjax", "train", "--config", "laser_tof", "--print_config"],
                           env=env, cwd=run, capture_output=True, text=True, timeout=300)
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "model.drop_path_rate=0.0" in shown.stdout and "model.max_depth=40.0" in shown.stdout
