"""Doctest namespace for the docstring examples in src/ (every example may use ``torch``)."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _doctest_torch(doctest_namespace):
    doctest_namespace["torch"] = torch
