"""Shared test fixtures.

Cross-checks against independent implementations need the ``crosscheck`` extra
(SimpleITK, about 264 MB), which the README's test command does not install: a test
that takes the ``sitk`` fixture is marked ``crosscheck`` and skips, saying how to
install it, when SimpleITK is missing. ``.ci/run`` installs the extra and runs them
(``pytest -m crosscheck``).
"""

from __future__ import annotations

import pytest

CROSSCHECK_REASON = ("cross-check against SimpleITK skipped: SimpleITK is not installed "
                     "(pip install -e \".[crosscheck]\")")


@pytest.fixture
def sitk():
    """The SimpleITK module, or a skip with the reason and the install command."""
    return pytest.importorskip("SimpleITK", reason=CROSSCHECK_REASON)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "sitk" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.crosscheck)
