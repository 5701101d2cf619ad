"""The docs name the paper, and every command line they show is one the CLI accepts.

Each indented `lfscan ...` (or `.venv/bin/lfscan ...`) line of the README, the paper reproduction
guide and the model card is parsed by the real command (every option exists and takes its value);
running them is tests/cli/test_help_examples.py's job for --help and the guide's own (minutes-long
flights, trainings). Cheap: about 0.5 s.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT

DOCS = ("README.md", "examples/paper/README.md", "policies/default/README.md")
PAPER_TITLE = (
    "Leader-Follower Coordination in UAV Swarms for Autonomous 3D Exploration via Reinforcement Learning"
)


def doc_commands(path: Path) -> list[str]:
    """Indented (code block) lines that run lfscan, comments after # cut, `\\` continuations joined."""
    out: list[str] = []
    lines: list[str] = []
    for line in path.read_text().splitlines():
        if lines and lines[-1].endswith("\\"):
            lines[-1] = lines[-1][:-1].rstrip() + " " + line.strip()
        else:
            lines.append(line)
    for line in lines:
        if not line.startswith("    ") or " [--" in line:  # code only; a synopsis (`[--opt X]`) is no command
            continue
        s = line.strip()
        for prefix in ("nice -n 5 ", "flock /tmp/lfscan-sitl.lock "):
            s = s.removeprefix(prefix)
        s = re.sub(r"^\.venv/bin/lfscan ", "lfscan ", s)
        if s.startswith("lfscan "):
            out.append(s.split(" #", 1)[0].strip())
    return out


CASES = [(doc, cmd) for doc in DOCS for cmd in doc_commands(REPO_ROOT / doc)]


def test_the_docs_show_commands() -> None:
    counts = {doc: sum(1 for d, _ in CASES if d == doc) for doc in DOCS}
    assert counts["README.md"] >= 10 and counts["examples/paper/README.md"] >= 8, counts


@pytest.mark.parametrize(("doc", "command"), CASES, ids=[f"{d}: {c}" for d, c in CASES])
def test_doc_command_parses(doc: str, command: str) -> None:
    from lfscan_cli.cli.help_conventions import command as root_command
    from lfscan_cli.cli.main import app

    words = shlex.split(command)[1:]
    cmd = root_command(app)
    name = []
    while getattr(cmd, "commands", None) and words and words[0] in cmd.commands:
        name.append(words[0])
        cmd = cmd.commands[words.pop(0)]
    assert not getattr(cmd, "commands", None), f"{doc}: `{command}` names no command"
    cmd.make_context(" ".join(name), words)  # raises on an unknown option or a bad value


def test_the_paper_is_cited_by_name() -> None:
    readme = (REPO_ROOT / "README.md").read_text()
    card = (REPO_ROOT / "policies" / "default" / "README.md").read_text()
    guide = (REPO_ROOT / "examples" / "paper" / "README.md").read_text()
    for text in (readme, card, guide):
        assert PAPER_TITLE in " ".join(text.split()) and "ICINCO 2025" in text
        assert "Kathrein" in text
    cff = (REPO_ROOT / "CITATION.cff").read_text()
    assert cff.startswith("cff-version: 1.2.0\n")
    assert PAPER_TITLE in cff and "family-names: Döller" in cff
