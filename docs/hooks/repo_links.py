"""mkdocs hook: links from a page to files of the repository outside ``docs/``.

The pages link to ``experiments/…`` and ``benchmarks/…`` by relative paths, which work on
GitHub and in a checkout. In the site such a link becomes a link to the file in the
repository (``repo_url``; an image: to its raw file); a link to a file that does not exist
is a warning, which fails ``mkdocs build --strict``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.repo_links")
_LINK = re.compile(r"(?P<bang>!?)\[(?P<text>[^\]]*)\]\((?P<target>[^)\s#]+)(?P<anchor>#[^)\s]*)?\)")


def on_page_markdown(markdown, page, config, files):
    docs = Path(config["docs_dir"]).resolve()
    root = docs.parent
    here = (docs / page.file.src_path).parent
    repo = (config.get("repo_url") or "").rstrip("/")

    def rewrite(m: re.Match) -> str:
        target = m["target"]
        if re.match(r"^[a-z]+:", target) or target.startswith("/"):
            return m[0]
        path = (here / target).resolve()
        if path.is_relative_to(docs):
            return m[0]
        if not path.is_relative_to(root) or not path.exists():
            log.warning("%s links to %s, which is not a file of the repository", page.file.src_path, target)
            return m[0]
        rel = path.relative_to(root).as_posix()
        kind = "raw" if m["bang"] else "tree" if path.is_dir() else "blob"
        return f"{m['bang']}[{m['text']}]({repo}/{kind}/main/{rel}{m['anchor'] or ''})"

    return _LINK.sub(rewrite, markdown)
