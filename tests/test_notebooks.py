"""Every notebook in notebooks/ executes without error (on the quick preset where it trains)."""

import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 1


@pytest.mark.slow
@pytest.mark.parametrize(
    "path",
    [
        # the results notebook reads the session's quick study: on its worker (test_reproduce)
        pytest.param(p, marks=pytest.mark.xdist_group("quick_study")) if "results" in p.stem else p
        for p in NOTEBOOKS
    ],
    ids=[p.stem for p in NOTEBOOKS],
)
def test_notebook_executes(path, tmp_path, monkeypatch, request):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    if "results" in path.stem:  # reads a study directory: the session's quick study
        study, _ = request.getfixturevalue("quick_study")
        monkeypatch.setenv("DISTIL_JAX_RESULTS", str(study))
    monkeypatch.setenv("DISTIL_JAX_NOTEBOOK_OUT", str(tmp_path))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors
