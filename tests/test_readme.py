"""The README and the docs say what the code does: their Python blocks run, and every `dextele ...` command line
they show names commands and options that exist."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def code_blocks(path: Path, *languages: str) -> list[tuple[int, str]]:
    """``(first line number, text)`` of each fenced block tagged with one of ``languages`` ("" for untagged)
    in a Markdown file."""
    blocks, lines = [], path.read_text(encoding="utf-8").splitlines()
    start, language = None, None
    for i, line in enumerate(lines):
        stripped = line.strip()
        if start is None and stripped.startswith("```"):
            start, language = i + 1, stripped[3:].strip()
        elif start is not None and stripped == "```":
            if language in languages:
                blocks.append((start + 1, "\n".join(lines[start:i])))
            start = None
    return blocks


def test_code_block_reader_finds_fenced_blocks(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("text\n```python\nx = 1\n```\n```bash\ndextele plugins\n```\n  ```python\ny = 2\n  ```\n")
    assert code_blocks(doc, "python") == [(3, "x = 1"), (9, "y = 2")]
    assert code_blocks(doc, "bash") == [(6, "dextele plugins")]
    assert code_blocks(doc, "") == []
    doc.write_text("```\ndextele a \\\n  --b\n```\n")
    assert code_blocks(doc, "") == [(2, "dextele a \\\n  --b")]
    assert [c for _, _, c in command_lines([doc])] == ["dextele a --b"]


@pytest.mark.parametrize("line, block", code_blocks(ROOT / "README.md", "python"), ids=lambda v: str(v)[:12])
def test_readme_python_block_runs(line, block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    script = tmp_path / f"readme_line_{line}.py"
    script.write_text(block)
    runpy.run_path(str(script), run_name="__main__")


def test_readme_has_a_python_quick_start():
    blocks = [b for _, b in code_blocks(ROOT / "README.md", "python")]
    assert any("retarget_motion" in b and ".step(" in b for b in blocks)


def command_lines(paths=DOCS) -> list[tuple[str, int, str]]:
    """``(file name, line, command)`` of every command starting with ``dextele `` in a shell or untagged block
    (continuation lines joined, comments dropped)."""
    out = []
    for path in paths:
        for start, block in code_blocks(path, "bash", "sh", ""):
            lines = block.splitlines()
            k = 0
            while k < len(lines):
                first, text = k, lines[k].split("#", 1)[0].rstrip()
                while text.endswith("\\") and k + 1 < len(lines):
                    k += 1
                    text = text[:-1].rstrip() + " " + lines[k].split("#", 1)[0].strip()
                text = text.strip().removeprefix(".venv/bin/")
                if text.startswith("dextele "):
                    out.append((path.name, start + first, text))
                k += 1
    return out


def resolve(group: click.Group, words: list[str]) -> list[click.Command]:
    """The commands a documented line names: subcommand words (``a|b`` names alternatives) walked from the
    top group until a word is not a subcommand."""
    current = [group]
    for word in words:
        names = word.split("|")
        groups = [c for c in current if isinstance(c, click.Group)]
        found = [cmd for g in groups for n in names
                 if (cmd := g.get_command(click.Context(g), n)) is not None]
        if not groups or not found:
            break
        current = found
    return current


def test_documented_command_lines_are_found():
    lines = command_lines()
    assert len(lines) > 30 and {name for name, _, _ in lines} >= {"README.md", "adding-a-robot.md"}


@pytest.mark.parametrize("doc, line, command", command_lines(), ids=lambda v: str(v))
def test_documented_command_exists_with_its_options(doc, line, command):
    from dextele.cli import cli

    words = command.split()[1:]
    commands = resolve(cli, words)
    assert all(not isinstance(c, click.Group) for c in commands), \
        f"{doc}:{line}: {command!r} names no command (stops at a group)"
    options = {opt for c in commands for p in c.params for opt in (*p.opts, *p.secondary_opts)}
    for flag in re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", command):
        assert flag in options, f"{doc}:{line}: {command!r}: {flag} is not an option of it; it has {sorted(options)}"


def test_drift_check_catches_an_option_that_does_not_exist():
    from dextele.cli import cli

    commands = resolve(cli, "robots show yumi".split())
    assert [c.name for c in commands] == ["show"]
    options = {opt for c in commands for p in c.params for opt in p.opts}
    assert "--json" in options and "--no-such-flag" not in options
    assert [c.name for c in resolve(cli, "robots list|show NAME".split())] == ["list", "show"]
