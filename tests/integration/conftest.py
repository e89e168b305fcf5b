"""The integration tests' kit: every module under ``tests/integration`` is marked ``integration``
(``pytest -m "not integration"`` runs the unit tests alone), and the fixtures below hand out the
one process harness (:class:`labkit.Nodes`), which ends what it started when the test ends.

The code lives in :mod:`labkit`; this file only exposes it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from . import labkit

_HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _HERE in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.integration)


@pytest.fixture
def nodes(tmp_path):
    """A :class:`labkit.Nodes` on ``{tmp_path}/run``: every process it started is ended (its process
    group too) when the test ends, passed or failed."""
    with labkit.Nodes(tmp_path / "run", logs=tmp_path) as n:
        yield n
