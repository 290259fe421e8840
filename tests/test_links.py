"""Every relative markdown link in README.md, docs/, benchmarks/ and lab/ resolves to a file or folder
of the repository (anchors are not checked; web links are skipped)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)


def markdown_files():
    yield ROOT / "README.md"
    for top in ("docs", "benchmarks", "lab"):
        yield from sorted((ROOT / top).rglob("*.md"))


def broken_links(path: Path):
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code is not a link
    for target in LINK.findall(text):
        if re.match(r"[a-z][a-z0-9+.-]*:", target) or target.startswith(("#", "<")):
            continue
        file = target.split("#", 1)[0]
        if file and not (path.parent / file).exists():
            yield target


def test_every_relative_markdown_link_resolves():
    broken = {str(p.relative_to(ROOT)): list(broken_links(p)) for p in markdown_files()}
    broken = {k: v for k, v in broken.items() if v}
    assert broken == {}, "\n".join(f"{k}: {', '.join(v)}" for k, v in sorted(broken.items()))
