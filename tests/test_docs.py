"""The repository stands alone: every file the code and the docs point to is in it."""

import pathlib
import re

import pytest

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


def _commands(text: str) -> set[tuple[str, str]]:
    """``(kind, name)`` of every ``regionreach CMD``, ``make TARGET`` and ``python benchmarks/X.py``
    a page tells its reader to run (in code spans and code blocks)."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, re.S) + re.findall(r"`([^`\n]+)`", text)
    code = re.sub(r"#.*", "", "\n".join(blocks))  # not the comments
    found = {("regionreach", m) for m in re.findall(r"(?:^|[\s/])regionreach ([a-z][a-z-]*)", code, re.M)}
    found |= {("make", m) for m in re.findall(r"(?:^|\s)make ([a-z][a-z-]*)", code, re.M)}
    found |= {
        ("file", m)
        for m in re.findall(
            r"(?<![\w/.~-])((?:benchmarks|sweeps|docs|tests|regionreach_jax)/[\w./-]*\w)", code
        )
    }
    return found


def test_every_command_and_file_the_docs_name_exists():
    subcommands = set(
        re.findall(r'sub\.add_parser\(\s*"([a-z-]+)"', (ROOT / "regionreach_jax" / "cli.py").read_text())
    )
    targets = set(re.findall(r"^([a-z][a-z-]*):", (ROOT / "Makefile").read_text(), re.M))
    named = {(doc.name, kind, name) for doc in DOCS for kind, name in _commands(doc.read_text())}
    assert {kind for _, kind, _ in named} == {"regionreach", "make", "file"}  # the scan sees each kind
    missing = [
        item
        for item in named
        if (item[1] == "regionreach" and item[2] not in subcommands)
        or (item[1] == "make" and item[2] not in targets)
        or (item[1] == "file" and not _is_repo_path(item[2]))
    ]
    assert not missing, sorted(missing)


def _is_repo_path(ref: str) -> bool:
    """A named file or folder of the repository; outputs a command writes (under ``out/``,
    or a JSON a benchmark's ``--json`` writes) are not expected to exist."""
    return (ROOT / ref).exists() or ref.startswith(OUTPUTS)


OUTPUTS = ("benchmarks/results/", "docs/reproduction_data")
"""Folders commands write into (a benchmark's ``--json``, the report's raw tables)."""


def test_no_page_is_an_archive():
    """The README is the front door and every guide page one job: none grows past a screenful
    of screens (about 250 lines for the README, 400 for a page)."""
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250
    long = {doc.name: n for doc in DOCS[1:] if (n := len(doc.read_text().splitlines())) > 400}
    assert not long, long


@pytest.mark.slow  # the example's rollouts, sweep and 2-step tune compile for about two minutes
def test_the_readme_example_runs(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)  # the example writes under out/
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "diverged at t = 1.01" in printed and "completed" in printed
    assert (tmp_path / "out" / "readme_paper" / "animation.gif").exists()
    assert (tmp_path / "out" / "readme_tune" / "tuned.toml").exists()
