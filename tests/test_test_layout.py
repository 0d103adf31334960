"""The test tree's own rule: ``conftest`` is imported at a module's top only.

Under pytest-xdist a worker also collects tests/vcan/conftest.py, which is a module named
``conftest`` too; an import inside a test function runs after collection and can get that one
(ImportError: cannot import name 'FIXTURES' from tests/vcan/conftest.py). At the top of a module
it runs while that module is collected, beside the conftest of its own folder.
"""

from __future__ import annotations

import re

from conftest import REPO

INDENTED = re.compile(r"^[ \t]+(from conftest import|import conftest)", re.M)


def test_no_test_imports_conftest_inside_a_function():
    offenders = [
        f"{path.relative_to(REPO)}:{text[: m.start()].count(chr(10)) + 1}"
        for path in sorted((REPO / "tests").glob("test_*.py"))
        for text in [path.read_text()]
        for m in INDENTED.finditer(text)
    ]
    assert offenders == [], f"import conftest at the module's top: {offenders}"
