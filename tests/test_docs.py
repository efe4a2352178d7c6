"""The documentation's code is honest: README.md and docs/*.md.

- every ```python block runs as written: a block that talks to a server (it names port 7447) runs
  against a real `kf-serve --ckpt checkpoints/dexart-bucket-small` on a free loopback port (the
  block's 7447 replaced by that port); the others just run. Each block runs in a fresh
  `python -c` process.
- every command line in a ```bash block that starts with one of the project's commands (kf-train,
  kf-serve, kf-client, kf-router, kf-collect, kf-analyze, kf-eval, kf-reload) parses with that command's own
  argparse parser: trailing `# ...` comments are stripped, backslash continuations joined, and
  leading `VAR=value` words skipped. No line is skipped for placeholders: the docs keep
  placeholders (`<replica>`, `[--json PATH]`) out of ```bash blocks, in prose or plain ``` blocks.
- the README is at most 200 lines; no line numbers the project's work periods (the word session
  followed by a number) or points at files outside the repository (the platform and design notes
  beside it, the shared folder above it); relative links point at files (and headings) that exist,
  and every `results/*.json` a figure cites exists.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "experiments" / "README.md"]
BIN = Path(sys.executable).parent
CKPT = ROOT / "checkpoints" / "dexart-bucket-small"
ENV = {**os.environ, "MUJOCO_GL": "egl", "RERUN_ANALYTICS": "false", "OMP_NUM_THREADS": "1",
       "PYTHONUNBUFFERED": "1"}
TOOLS = ("kf-train", "kf-serve", "kf-client", "kf-router", "kf-collect", "kf-analyze", "kf-eval", "kf-reload")
FENCE = re.compile(r"^\s*```\s*([\w+-]*)\s*$")


def code_blocks(path: Path, lang: str) -> list[tuple[int, str]]:
    """(line number of the opening fence, text) of every fenced block of that language."""
    out, cur, start, cur_lang = [], None, 0, None
    for i, line in enumerate(path.read_text().splitlines(), 1):
        m = FENCE.match(line)
        if m and cur is None:
            cur, start, cur_lang = [], i, m.group(1)
        elif m and cur is not None and not m.group(1):
            if cur_lang == lang:
                out.append((start, "\n".join(cur) + "\n"))
            cur = None
        elif cur is not None:
            cur.append(line)
    assert cur is None, f"{path.name}: unclosed code block at line {start}"
    return out


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


# ---------------------------------------------------------------------------------------------- python blocks
PY_BLOCKS = [pytest.param(doc, line, text, id=f"{_rel(doc)}:{line}")
             for doc in DOCS for line, text in code_blocks(doc, "python")]


from koopmanflow.protocol.transport import free_port as _free_port  # noqa: E402


@pytest.fixture(scope="module")
def kf_serve_port():
    """The bundled checkpoint served by a real kf-serve on a free loopback port; stopped at the end."""
    pytest.importorskip("torch")
    port = _free_port()
    args = [str(BIN / "kf-serve"), "--ckpt", str(CKPT), "--listen", f"tcp/127.0.0.1:{port}", "--threads", "1"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=ROOT)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(x) for x in p.stdout], daemon=True)
    reader.start()
    try:
        t0 = time.monotonic()
        while not any(x.startswith("kf-serve: serving") for x in lines):
            if p.poll() is not None:
                raise AssertionError(f"kf-serve exited ({p.returncode}) before serving:\n{''.join(lines)}")
            if time.monotonic() - t0 > 120:
                raise AssertionError(f"kf-serve did not serve within 120 s:\n{''.join(lines)}")
            time.sleep(0.05)
        yield port
    finally:
        if p.poll() is None:
            p.terminate()  # SIGTERM: kf-serve answers what is queued and exits
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        reader.join(5)


@pytest.mark.parametrize("doc,line,code", PY_BLOCKS)
def test_python_block_runs(doc, line, code, request):
    pytest.importorskip("mujoco")  # the blocks build envs; the base install has none
    if "7447" in code:
        port = request.getfixturevalue("kf_serve_port")
        code = code.replace("7447", str(port))
    try:
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True,
                           timeout=300)
    except subprocess.TimeoutExpired as e:
        raise AssertionError(f"{_rel(doc)}:{line}: the block ran past 300 s:\n{e.stdout}\n{e.stderr}") from None
    assert r.returncode == 0, f"{_rel(doc)}:{line}: the block failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"


def test_there_are_python_blocks():
    assert any("7447" in p.values[2] for p in PY_BLOCKS), "the README's Python example (against kf-serve) is gone"


# ---------------------------------------------------------------------------------------------- bash command lines
def command_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, argv) of every project command in the file's ```bash blocks."""
    out = []
    for start, text in code_blocks(path, "bash"):
        pending, first = "", 0
        for i, raw in enumerate(text.splitlines(), start + 1):
            line = re.sub(r"(^|\s)#.*$", "", raw).rstrip()  # a comment starts at a '#' after whitespace
            if not pending:
                first = i
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            full, pending = (pending + line).strip(), ""
            if not full:
                continue
            argv = shlex.split(full)
            while argv and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", argv[0]):
                argv = argv[1:]  # VAR=value prefixes
            if argv and argv[0] in TOOLS:
                out.append((first, argv))
        assert not pending, f"{path.name}: a backslash continuation runs off the end of the block at line {start}"
    return out


CMDS = [pytest.param(argv, id=f"{_rel(doc)}:{line}:{argv[0]}") for doc in DOCS for line, argv in command_lines(doc)]


class _Captured(Exception):
    def __init__(self, parser: argparse.ArgumentParser):
        self.parser = parser


def _parser_of_main(main) -> argparse.ArgumentParser:
    """The parser a main() builds inline: its first parse_args call is stopped and the parser kept."""
    def grab(self, *a, **k):
        raise _Captured(self)

    with mock.patch.object(argparse.ArgumentParser, "parse_args", grab):
        try:
            main([])
        except _Captured as c:
            return c.parser
    raise AssertionError(f"{main.__module__}.main() did not parse its arguments")


def build_parser(tool: str) -> argparse.ArgumentParser:
    if tool == "kf-train":
        from koopmanflow.policy.train import build_parser as b
    elif tool == "kf-serve":
        from koopmanflow.server.serve import build_parser as b
    elif tool == "kf-client":
        from koopmanflow.client.cli import build_parser as b
    elif tool == "kf-eval":
        from koopmanflow.evaluate import build_parser as b
    elif tool == "kf-router":
        from koopmanflow.server.router import build_parser as b
    elif tool == "kf-collect":
        from koopmanflow.envs.collect import main
        return _parser_of_main(main)
    elif tool == "kf-analyze":
        from koopmanflow.telemetry.analyze import main
        return _parser_of_main(main)
    elif tool == "kf-reload":
        from koopmanflow.client.admin import main
        return _parser_of_main(main)
    else:
        raise KeyError(tool)
    return b()


@pytest.mark.parametrize("argv", CMDS)
def test_command_line_parses(argv):
    if argv[0] in ("kf-train", "kf-serve", "kf-eval"):
        pytest.importorskip("torch")
    parser = build_parser(argv[0])

    def error(message):
        raise AssertionError(f"`{shlex.join(argv)}` does not parse: {message}")

    parser.error = error
    parser.parse_args(argv[1:])


def test_the_docs_show_every_command():
    shown = {p.values[0][0] for p in CMDS}
    assert shown >= {"kf-serve", "kf-client", "kf-router", "kf-collect", "kf-train", "kf-analyze", "kf-eval"}, shown


# ---------------------------------------------------------------------------------------------- wording and links
FORBIDDEN = [(re.compile(r"\bsession \d", re.I), "a numbered work period"),
             (re.compile(r"PLATFORM\.md|DESIGN\.md|\.\./shared"), "a file outside the repository"),
             (re.compile(r"as the issue\s+asks", re.I), "the issue tracker's voice")]


def test_readme_is_short():
    n = len((ROOT / "README.md").read_text().splitlines())
    assert n <= 200, f"README.md has {n} lines; move reference material into docs/"


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_wording(doc):
    bad = [f"{_rel(doc)}:{i}: {why}: {line.strip()}" for i, line in enumerate(doc.read_text().splitlines(), 1)
           for rx, why in FORBIDDEN if rx.search(line)]
    assert not bad, "\n".join(bad)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


@pytest.mark.parametrize("doc", DOCS, ids=_rel)
def test_links_and_results_exist(doc):
    text = doc.read_text()
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue  # http(s):, mailto:
        path, _, anchor = target.partition("#")
        f = (doc.parent / path).resolve() if path else doc
        if not f.exists():
            bad.append(f"link to a missing file: {target}")
        elif anchor and f.suffix == ".md":
            heads = [_slug(h) for h in re.findall(r"^#+\s+(.*)$", f.read_text(), re.M)]
            if anchor not in heads:
                bad.append(f"link to a missing heading: {target}")
    for name in set(re.findall(r"results/[\w.-]+\.json", text)):
        if not (ROOT / name).exists():
            bad.append(f"cites {name}, which does not exist")
    assert not bad, f"{_rel(doc)}:\n" + "\n".join(bad)
