"""The README's configuration reference is the schema's own description (declared once)."""

from __future__ import annotations

from pathlib import Path

from firmware_py.config import Config
from firmware_py.schema import describe

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_configuration_reference_matches_the_schema():
    text = README.read_text(encoding="utf-8")
    start, end = "<!-- config-reference:start -->\n", "\n<!-- config-reference:end -->"
    assert start in text and end in text
    table = text.split(start, 1)[1].split(end, 1)[0].strip()
    assert table == describe(Config).strip(), "run `omr describe-config` and paste it into README.md"


def test_readme_names_the_two_commands():
    text = README.read_text(encoding="utf-8")
    assert "make demo" in text and "make test" in text
