"""notebooks/quickstart.ipynb runs top to bottom without errors."""

import os

import nbformat
from nbclient import NotebookClient

from standin import REPO


def test_quickstart_notebook_executes(tmp_path):
    nb = nbformat.read(os.path.join(REPO, "notebooks", "quickstart.ipynb"), as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the panel picture
    text = "".join(o.get("text", "") for o in outputs)
    assert "7,610,537 parameters" in text and "nearest fill" in text
