"""The repository stands alone: every file the code and the docs point to is in it."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
SOURCES = [*ROOT.glob("regionreach_jax/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("benchmarks/*.py")]
DOCS = [ROOT / "README.md", *ROOT.glob("docs/*.md")]


def _exists(ref: str) -> bool:
    """A path (``docs/MODEL.md``) must exist from the root; a bare name (an output file such
    as ``REPRODUCTION.md``, or ``f"{out}/..."``) must be some file of the repository."""
    if "/" in ref.strip("/"):
        return (ROOT / ref).exists()
    name = ref.strip("/")
    return any(path.name == name for path in [*DOCS, *ROOT.glob("*.md")])


def test_every_markdown_file_the_code_names_exists():
    named = {(src, ref) for src in SOURCES for ref in re.findall(r"[\w./-]*\w\.md\b", src.read_text())}
    assert any(ref == "docs/MODEL.md" for _, ref in named)  # the scan does see references
    missing = [(src.name, ref) for src, ref in named if not _exists(ref)]
    assert not missing, missing


def test_every_local_link_in_the_docs_exists():
    links = {
        (doc, target.split("#")[0])
        for doc in DOCS
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text())
        if not re.match(r"[a-z]+://|#", target)
    }
    assert links
    missing = [(doc.name, t) for doc, t in links if not (doc.parent / t).exists()]
    assert not missing, missing


def test_model_doc_names_every_reading():
    text = (ROOT / "docs" / "MODEL.md").read_text()
    for n in range(1, 10):
        assert f"**[C{n}]**" in text, f"[C{n}]"
