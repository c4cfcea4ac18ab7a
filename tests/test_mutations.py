"""The breakages of ``tests/mutate_safety.py`` still match the source they break.

The script stops at the first breakage whose text is not once in its file (the rule moved);
this finds that in the suite, without running the long script.
"""

from __future__ import annotations

import pytest
from mutate_safety import BREAKAGES, ROOT


@pytest.mark.parametrize("name", sorted(BREAKAGES))
def test_every_breakage_matches_its_file_once(name: str) -> None:
    path, subs = BREAKAGES[name]
    text = (ROOT / path).read_text(encoding="utf-8")
    for old, new in subs:
        assert text.count(old) == 1, f"{name}: {old!r} is in {path} {text.count(old)} times"
        text = text.replace(old, new)
    assert text != (ROOT / path).read_text(encoding="utf-8")
