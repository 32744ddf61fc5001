"""The documentation's links and commands: every relative link (markdown links and images) of
README.md and docs/*.md resolves to an existing file (and its #anchor to a heading of the target
page), and every `python -m MODULE` they name answers `--help` with exit status 0.

The `--help` runs share one interpreter that imports the third-party libraries once and forks
a child per distinct command (`_HELP_RUNNER`), so the file takes seconds, not a minute of
repeated JAX imports; a command that fails there is run again in a fresh interpreter, and that
run's result is the one reported."""

from __future__ import annotations

import functools
import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# Modules of other projects that the docs run with `python -m` (set-up, the test runner).
EXTERNAL_MODULES = {"venv", "pip", "pytest"}
# `python -m sand_jax <command>`: the package's subcommands, each with its own --help.
SUBCOMMANDS = {"sand_jax": {"export", "describe", "match"}}

_FENCE = re.compile(r"^ {0,3}(```|~~~).*?^ {0,3}\1[^\n]*$", re.M | re.S)
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+[\"'(][^)]*)?\)")
_REF_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s.*)?$", re.M)
_HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=[\"']([^\"']+)[\"']", re.I)
_HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$", re.M)
_PYTHON_M = re.compile(r"python(?:3(?:\.\d+)?)?\s+-m\s+([A-Za-z_][\w.]*)(?:[ \t]+([a-z][\w-]*))?")


def _read(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _prose(text: str) -> str:
    """The text outside fenced code blocks and code spans (where brackets are not links)."""
    return _CODE_SPAN.sub("", _FENCE.sub("", text))


def _links(text: str) -> list[str]:
    prose = _prose(text)
    return _LINK.findall(prose) + _REF_DEF.findall(prose) + _HTML_SRC.findall(prose)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text stays
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


@functools.cache
def _anchors(path: Path) -> frozenset[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, heading in _HEADING.findall(_FENCE.sub("", _read(path))):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return frozenset(out)


def _is_external(target: str) -> bool:
    return bool(re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target)) or target.startswith("//")


def _link_errors(page: Path) -> list[str]:
    errors = []
    for target in _links(_read(page)):
        if not target or _is_external(target):
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        where = f"{page.relative_to(ROOT)}: {target}"
        if not dest.exists():
            errors.append(f"{where}: no such file {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif anchor and dest.suffix == ".md" and anchor.lower() not in _anchors(dest):
            errors.append(f"{where}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    return errors


def _project_packages() -> set[str]:
    return {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}


def _commands() -> dict[tuple[str, ...], list[str]]:
    """Each distinct `python -m` command of the docs (module, or module and subcommand) and the
    pages naming it."""
    commands: dict[tuple[str, ...], list[str]] = {}
    for page in PAGES:
        for module, word in _PYTHON_M.findall(_read(page)):
            module = module.rstrip(".")
            if module in EXTERNAL_MODULES or module.isupper():  # MODULE: a placeholder
                continue
            sub = word if word in SUBCOMMANDS.get(module, ()) else None
            key = (module, sub) if sub else (module,)
            names = commands.setdefault(key, [])
            name = str(page.relative_to(ROOT))
            if name not in names:
                names.append(name)
    return commands


COMMANDS = _commands()


def test_pages_found():
    assert (ROOT / "README.md") in PAGES and len(PAGES) > 1, PAGES
    assert ("train.main",) in COMMANDS, "the README's training command was not recognised"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    errors = _link_errors(page)
    assert not errors, "broken links:\n" + "\n".join(errors)


def test_link_parser():
    text = (
        "[a](x.md) ![b](../results/c.png) [c](https://e.org/x) `[d](not-a-link)`\n"
        "```\n[e](in-code)\n```\n[f]: ref.md\n[g](y.md#Some-Heading) <img src=\"z.png\">\n"
    )
    assert _links(text) == ["x.md", "../results/c.png", "https://e.org/x", "y.md#Some-Heading", "ref.md", "z.png"]
    assert _slug("`python -m sand_jax export`: ONNX and StableHLO") == "python--m-sand_jax-export-onnx-and-stablehlo"
    assert _slug("Mixed precision on CPUs: oneDNN convolutions (#18)") == "mixed-precision-on-cpus-onednn-convolutions-18"
    assert _slug("The paper's comparison on equal terms") == "the-papers-comparison-on-equal-terms"
    assert _PYTHON_M.findall(".venv/bin/python -m train.main --steps 3; python3 -m sand_jax export M") == [
        ("train.main", ""), ("sand_jax", "export")]


# Runs `python -m MODULE [SUB] --help` for every command given as JSON on argv: the
# third-party libraries the programs share are imported once, then every command runs in a
# forked child (a few at a time) that imports the project's own modules afresh, so a project
# import error or cycle is not masked, and a run costs the project's imports only.
_HELP_RUNNER = r"""
import json, os, runpy, shutil, sys, tempfile, traceback
for name in ("numpy", "scipy", "cv2", "skimage", "jax", "flax", "optax", "orbax.checkpoint", "grain"):
    try:
        __import__(name)
    except Exception:
        pass
commands = [tuple(c) for c in json.loads(sys.argv[1])]
jobs = max(2, min(4, os.cpu_count() or 2))
results, running, todo = {}, {}, list(commands)
tmp = tempfile.mkdtemp(prefix="sand_jax_docs_")
def start(i, command):
    out, err = os.path.join(tmp, f"{i}.out"), os.path.join(tmp, f"{i}.err")
    pid = os.fork()
    if pid:
        running[pid] = (command, out, err)
        return
    code = 1
    try:
        fo, fe = os.open(out, os.O_WRONLY | os.O_CREAT), os.open(err, os.O_WRONLY | os.O_CREAT)
        os.dup2(fo, 1), os.dup2(fe, 2)
        sys.argv = ["-m", *command[1:], "--help"]
        runpy.run_module(command[0], run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        os._exit(code)
for i, command in enumerate(todo):
    while len(running) >= jobs:
        pid, status = os.wait()
        command_done, out, err = running.pop(pid)
        results[command_done] = (os.waitstatus_to_exitcode(status), open(out).read(), open(err).read())
    start(i, command)
while running:
    pid, status = os.wait()
    command_done, out, err = running.pop(pid)
    results[command_done] = (os.waitstatus_to_exitcode(status), open(out).read(), open(err).read())
shutil.rmtree(tmp, ignore_errors=True)
json.dump([[list(k), *v] for k, v in results.items()], sys.stdout)
"""


def _fresh_run(command, env):
    """One command in a fresh interpreter, exactly as the docs run it."""
    try:
        r = subprocess.run([sys.executable, "-m", *command, "--help"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=240)
        return r.returncode, r.stdout, r.stderr
    except subprocess.TimeoutExpired as e:
        return -1, "", f"timed out after {e.timeout} s"


@functools.cache
def _help_results() -> dict[tuple[str, ...], tuple[int, str, str]]:
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    keys = sorted(COMMANDS)
    results: dict[tuple[str, ...], tuple[int, str, str]] = {}
    if hasattr(os, "fork"):
        try:
            r = subprocess.run([sys.executable, "-c", _HELP_RUNNER, json.dumps(keys)], cwd=ROOT,
                               env=env, capture_output=True, text=True, timeout=300)
            if r.returncode == 0:
                results = {tuple(k): (rc, out, err) for k, rc, out, err in json.loads(r.stdout)}
        except (subprocess.TimeoutExpired, ValueError):
            results = {}
    # Anything that failed (or did not run) under the forking runner is run again on its own,
    # so that a failure is always the one a user would see.
    todo = [k for k in keys if results.get(k, (1,))[0] != 0]
    with ThreadPoolExecutor(max_workers=2) as pool:
        results.update(zip(todo, pool.map(lambda k: _fresh_run(k, env), todo)))
    return results


@pytest.mark.parametrize("command", sorted(COMMANDS), ids=lambda k: " ".join(k))
def test_python_m_help(command):
    pages = ", ".join(COMMANDS[command])
    top = command[0].split(".")[0]
    assert top in _project_packages(), (
        f"`python -m {command[0]}` (named in {pages}) is not a module of this project")
    returncode, stdout, stderr = _help_results()[command]
    assert returncode == 0, (
        f"`python -m {' '.join(command)} --help` (named in {pages}) exited {returncode}:\n"
        f"{stderr[-2000:]}")
    assert "usage" in stdout.lower(), stdout[-2000:]
