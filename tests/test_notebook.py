"""The walk-through notebooks run from top to bottom (executed, as CI requires)."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "fip_paper.ipynb"
MULTILOOP = NOTEBOOK.with_name("multiloop.ipynb")


@pytest.mark.notebook
def test_fip_notebook_executes(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}})
    client.execute()
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.get("outputs", []))
    assert "certified: True" in text  # the default synthesis certifies the paper's problem
    assert "derived poles" in text


@pytest.mark.notebook
def test_multiloop_notebook_executes(monkeypatch):
    """The two-loop walk-through: qftex15's published design checked and its loops'
    bounds drawn; the synthesis of the notebook's small 2×2 (QFTSYNTH_NOTEBOOK_QUICK:
    qftex15's own synthesis takes minutes), certified on the 2×2 closed loop."""
    monkeypatch.setenv("QFTSYNTH_NOTEBOOK_QUICK", "1")
    nb = nbformat.read(MULTILOOP, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(MULTILOOP.parent)}})
    client.execute()
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.get("outputs", []))
    assert "khf per loop [dB]: [126.25, 115.69]" in text  # the toolbox's published design
    assert text.count("certified: True") == 2  # it, and the synthesized design
    assert "sum of the loops' khf" in text and "nichols_loop2.png" in text
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) >= 5  # the loops' bounds (twice), S, the steps, shown inline
