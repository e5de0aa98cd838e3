"""The numpydoc Examples of the workflow modules run as written (doctest)."""

import doctest
import importlib

import pytest

MODULES = ("dipole_rs.reconstruct", "dipole_rs.preview", "dipole_rs._interop", "dipole_rs.stacks", "dipole_rs.io",
           "dipole_rs.io._common")


@pytest.mark.parametrize("name", MODULES)
def test_examples(name):
    module = importlib.import_module(name)  # dipole_rs.reconstruct the attribute is the function
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (see above)"
