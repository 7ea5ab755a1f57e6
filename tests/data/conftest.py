import pytest

from tofjax.data import make_data


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """4 sequences x 3 frames at 48x64, written by make-data."""
    out = tmp_path_factory.mktemp("ds") / "tiny"
    assert make_data.main(["--out", str(out), "--seed", "3", "--sequences", "4", "--frames", "3",
                           "--height", "48", "--width", "64", "--quiet"]) == 0
    return str(out)
