"""The documentation site builds with Sphinx, warnings as errors (API reference included)."""

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
pytest.importorskip("myst_parser")
pytest.importorskip("furo")

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.mark.slow
def test_docs_build_without_warnings(tmp_path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "sphinx",
            "-W",
            "--keep-going",
            "-q",
            "-b",
            "html",
            str(DOCS),
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-4000:]
    api = (tmp_path / "api.html").read_text()
    for symbol in (
        "ModelBank",
        "BatchedAdamW",
        "StackedLinear",
        "depth_guided_samples",
        "composite_fields",
        "mesh_fields",
    ):
        assert symbol in api, symbol
    assert "KeyframeStore" in (tmp_path / "vmap_api.html").read_text()
