"""The manual cannot rot: every code block of README.md and docs/*.md runs here.

- ```python blocks run, each file's in order in one namespace, in a temporary working
  directory (so they must be self-contained and small).
- ```bash blocks: every command line that runs `nash-jax`, a script of `benchmarks/` or
  `experiments/`, or `python -m MODULE` has its arguments parsed by that program's own
  argparse parser (not executed: those are the full-size runs the docs describe), so a
  renamed or removed flag fails here. Other commands (`pip`, `pytest`, `git`) are not
  checked.
- ```text blocks (synopses with placeholders, program output) are not run.

Every fence must name one of these languages, and docs/GAMES.md's game must solve.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LANGUAGES = ("python", "bash", "text")
FENCE = re.compile(r"^```(\S*)\s*$")


def _blocks(page: Path) -> list[tuple[str, int, str]]:
    """`(language, first line number, code)` of every fenced block of `page`."""
    out, lang, start, lines = [], None, 0, []
    for k, line in enumerate(page.read_text().splitlines(), start=1):
        m = FENCE.match(line)
        if m and lang is None:
            lang, start, lines = m.group(1), k + 1, []
        elif line.startswith("```") and lang is not None:
            out.append((lang, start, "\n".join(lines)))
            lang = None
        elif lang is not None:
            lines.append(line)
    assert lang is None, f"{page.name}: a code block opened at line {start} is not closed"
    return out


def test_every_block_names_its_language() -> None:
    bad = [f"{p.relative_to(ROOT)}:{line} ({lang or 'no language'})"
           for p in PAGES for lang, line, _ in _blocks(p) if lang not in LANGUAGES]  # fmt: skip
    assert not bad, f"fences must be one of {LANGUAGES}: {bad}"


@pytest.mark.parametrize("page", [p for p in PAGES if any(b[0] == "python" for b in _blocks(p))],
                         ids=lambda p: p.name)  # fmt: skip
def test_python_blocks_run(page, tmp_path, monkeypatch) -> None:
    import types

    monkeypatch.chdir(tmp_path)
    module = types.ModuleType(f"docs_{page.stem.lower()}")  # a real module: classes defined
    monkeypatch.setitem(sys.modules, module.__name__, module)  # in a block are dataclasses
    for lang, line, code in _blocks(page):
        if lang == "python":
            exec(compile(code, f"{page.name}:{line}", "exec"), module.__dict__)  # noqa: S102


def _commands(code: str) -> list[list[str]]:
    """The checked command lines of a bash block, as argument lists after the program."""
    text = re.sub(r"\\\n", " ", code)
    out = []
    for line in text.splitlines():
        for part in line.split("&&"):
            words = shlex.split(part, comments=True)
            while words and (words[0] in ("time", "$") or "=" in words[0]):
                words = words[1:]
            if words[:2] == ["/usr/bin/time", "-v"]:
                words = words[2:]
            if not words:
                continue
            program = Path(words[0]).name
            if program == "nash-jax":
                out.append(["nash-jax", *words[1:]])
            elif program.startswith("python") and len(words) > 1:
                if words[1] == "-m" and words[2] not in ("venv", "pip", "pytest"):
                    out.append(["-m", *words[2:]])
                elif words[1].endswith(".py"):
                    out.append(words[1:])
    return out


class _Parsed(Exception):
    """Raised in place of running a program once its arguments parsed."""


@contextlib.contextmanager
def _parse_only(argv0: str, args: list[str]):
    real = argparse.ArgumentParser.parse_args

    def parse(self, args_=None, namespace=None):
        real(self, args_, namespace)
        raise _Parsed

    saved = sys.argv, list(sys.path)
    argparse.ArgumentParser.parse_args = parse
    sys.argv = [argv0, *args]
    try:
        yield
    finally:
        argparse.ArgumentParser.parse_args = real
        sys.argv, sys.path[:] = saved[0], saved[1]


def _check(command: list[str]) -> None:
    if command[0] == "nash-jax":
        from nash_jax.cli import _parser

        _parser().parse_args(command[1:])
        return
    if command[0] == "-m":
        with _parse_only(command[1], command[2:]), pytest.raises(_Parsed):
            runpy.run_module(command[1], run_name="__main__", alter_sys=True)
        return
    script = ROOT / command[0]
    assert script.is_file(), f"no script {command[0]}"
    with _parse_only(str(script), command[1:]), pytest.raises(_Parsed):
        sys.path.insert(0, str(script.parent))
        runpy.run_path(str(script), run_name="__main__")


BASH = [(p, line, cmd) for p in PAGES for lang, line, code in _blocks(p) if lang == "bash" for cmd in _commands(code)]


@pytest.mark.parametrize(("page", "line", "command"), BASH,
                         ids=[f"{p.name}:{line}:{' '.join(c[:2])}" for p, line, c in BASH])  # fmt: skip
def test_bash_commands_parse(page, line, command, monkeypatch) -> None:
    monkeypatch.chdir(ROOT)
    try:
        _check(command)
    except SystemExit as e:  # argparse's error (it printed why)
        pytest.fail(f"{page.name}:{line}: `{' '.join(command)}` does not parse (exit {e.code})")
