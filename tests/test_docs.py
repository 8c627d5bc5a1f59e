"""The documentation: the site builds strictly, and the README's and the tutorials' code runs.

Conventions of the pages (docs/tutorials/*.md, docs/howto/*.md, docs/gradients.md, README.md),
so that their code cannot go stale:

* every fenced ``python`` block of a page runs, in order, in one namespace per page, in a
  fresh working directory;
* a fenced ``bash`` block runs only when the line before it is ``<!-- test: run -->``;
  each of its lines is one command;
* a block preceded by ``<!-- test: skip -->`` does not run (a cluster, or a job of hours);
* ``NAME = VALUE  # small: SMALL`` runs as ``NAME = SMALL``; a command line ending in
  ``# small: ARGS`` runs with ``ARGS`` appended. The pages show the sizes a reader runs,
  the test the sizes this suite can afford.
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
#: The pages whose code runs: the tutorials, the how-to pages and the gradients page.
TUTORIALS = [*sorted((DOCS / "tutorials").glob("*.md")), *sorted((DOCS / "howto").glob("*.md")), DOCS / "gradients.md"]

_FENCE = re.compile(r"(?P<mark><!-- test: (?P<what>run|skip) -->\s*\n)?```(?P<lang>\w+)[^\n]*\n(?P<code>.*?)^```",
                    re.S | re.M)
_SMALL_ASSIGN = re.compile(r"^(?P<lhs>\s*[\w, ]+?\s*=\s*)(?P<rhs>.+?)\s*#\s*small:\s*(?P<small>.+)$", re.M)
_SMALL_ARGS = re.compile(r"\s*#\s*small:\s*(?P<args>.+)$")


def blocks(path: Path) -> list[tuple[str, str]]:
    """``(language, code)`` of the blocks of ``path`` the test runs, at their small sizes."""
    out = []
    for m in _FENCE.finditer(path.read_text()):
        lang, code, what = m["lang"], m["code"], m["what"]
        if what == "skip" or (lang == "bash" and what != "run") or lang not in ("python", "bash"):
            continue
        if lang == "python":
            code = _SMALL_ASSIGN.sub(lambda s: s["lhs"] + s["small"], code)
        out.append((lang, code))
    return out


def run_page(path: Path, workdir: Path) -> None:
    env = {**os.environ, "CI": "true", "MPLBACKEND": "Agg"}
    namespace: dict = {"__name__": "__main__"}
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        for lang, code in blocks(path):
            if lang == "python":
                exec(compile(code, str(path), "exec"), namespace)  # noqa: S102 - the page's own code
                continue
            for line in code.splitlines():
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                small = _SMALL_ARGS.search(line)
                cmd = line[:small.start()] + " " + small["args"] if small else line
                args = shlex.split(cmd, comments=True)
                if args[0] == "python":
                    args[0] = sys.executable
                done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
                assert done.returncode == 0, f"{path.name}: {cmd}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    finally:
        os.chdir(cwd)


def test_the_conventions_find_the_blocks():
    page = DOCS / "tutorials" / "t1-statistics.md"
    found = blocks(page)
    assert found and all(lang == "python" for lang, _ in found)
    assert "# small:" not in "".join(code for _, code in found)


@pytest.mark.parametrize("page", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs(page, tmp_path):
    if not blocks(page):
        pytest.skip(f"{page.name} has no block this suite runs")
    run_page(page, tmp_path)


def test_readme_quickstart_runs(tmp_path):
    assert blocks(ROOT / "README.md"), "the README's quickstart is a python block"
    run_page(ROOT / "README.md", tmp_path)


def test_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert not re.search(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text), "no commit hashes"
    assert not re.search(r"\brounds?\b", text, re.I), "no round-by-round history"


def test_no_reference_leaves_the_repository():
    for path in [ROOT / "README.md", *DOCS.rglob("*.md")]:
        assert ".".join(("DESIGN", "md")) not in path.read_text(), path  # the physics is docs/physics.md


def test_docs_build_strictly(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    pytest.importorskip("material")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-6000:]
    assert (tmp_path / "site" / "physics" / "index.html").exists()
