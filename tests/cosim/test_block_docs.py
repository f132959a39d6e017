"""docs/block_types.md lists every registered block type with every parameter of its class
and a unit for each: the file's table is the one the registry and the signatures give."""

from __future__ import annotations

import pytest
from lapcam.pipeline.cosim import block_docs
from lapcam.pipeline.cosim.block_types import BLOCK_TYPES


def test_the_documented_table_is_the_registrys():
    text = block_docs.DOC.read_text()
    assert block_docs.document_with_table(text) == text, (
        "docs/block_types.md is out of date: run python -m lapcam.pipeline.cosim.block_docs")
    for name in BLOCK_TYPES:     # the table is not empty: every type has its rows
        assert f"| `{name}` | `name` |" in text


def test_a_parameter_whose_name_has_no_unit_is_an_error_not_a_blank():
    with pytest.raises(KeyError, match="parameter 'stiffness' names no unit"):
        block_docs.unit_of("arm", "stiffness")
    assert block_docs.unit_of("arm", "rate_limit_m_per_s") == "m/s"
    assert block_docs.unit_of("force_controller", "ki_m_per_Ns") == "m/(N s)"
