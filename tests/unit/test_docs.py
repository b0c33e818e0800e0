"""Pages generated from module docstrings stay identical to them."""

from __future__ import annotations

from pathlib import Path

import pytest

import acoustic_channel_emulator.channel
import common.acoustic
import common.metrics

DOCS = Path(__file__).resolve().parents[2] / "docs"


@pytest.mark.parametrize(
    ("page", "module"),
    [("metrics.md", common.metrics), ("acoustic-packets.md", common.acoustic),
     ("channel.md", acoustic_channel_emulator.channel)],
)
def test_page_carries_the_module_docstring(page: str, module: object) -> None:
    text = (DOCS / page).read_text()
    assert module.__doc__ is not None
    assert module.__doc__.strip() in text, f"regenerate docs/{page} from {module}"
