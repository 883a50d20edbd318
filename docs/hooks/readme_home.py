"""mkdocs hook: the site's home page is the repository's README.md, its links made
relative to docs/ (``docs/paper.md`` -> ``paper.md``), so the front door is written once."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

README = Path(__file__).resolve().parents[2] / "README.md"


def home_page(text: str) -> str:
    """README.md as a page of docs/: links into docs/ lose the prefix."""
    return re.sub(r"\]\(docs/", "](", text)


def on_files(files: Files, config: Any) -> Files:
    """Add index.md, made from README.md."""
    files.append(File.generated(config, "index.md", content=home_page(README.read_text())))
    return files
