"""Brax's HTML replay made self-contained: every script inlined, nothing fetched from a CDN.

`brax.io.html.render` emits a page whose import map and script tags point at unpkg/jsdelivr
(es-module-shims, three.js, lil-gui, pako and Brax's viewer). `self_contained` swaps them for the
scripts vendored in `experiments/vendor/` (see its README and LICENSES.md): one bundle of the viewer
with three.js and lil-gui that defines `BraxViewer.Viewer`, and pako's inflate. It raises if the
page still refers to anything outside itself, e.g. after a Brax upgrade changed the template.
"""

from __future__ import annotations

import re
from pathlib import Path

VENDOR = Path(__file__).parent / "vendor"
VIEWER_JS = VENDOR / "brax_viewer.min.js"
PAKO_JS = VENDOR / "pako_inflate.min.js"

_REMOVE = (
    r'<link rel="shortcut icon"[^>]*>\s*',  # /favicon.ico: a request, and no icon offline
    r"<script async src=\"[^\"]*es-module-shims[^\"]*\"></script>\s*",
    r'<script type="importmap">.*?</script>\s*',
)
_PAKO = r'<script src="[^"]*pako[^"]*"></script>'
_MODULE = r'<script type="module">\s*import \{Viewer\} from \'viewer\';(.*?)</script>'
EXTERNAL = re.compile(r"""(src|href)\s*=\s*["'][^"']+|https?://|\bimport\b[^;\n]*\bfrom\b""")


def _inline(js: str) -> str:
    return "<script>\n" + js.replace("</script", "<\\/script") + "\n</script>"


def self_contained(page: str) -> str:
    """`page` (from brax.io.html.render) with its scripts inlined."""
    out = page
    for pattern in _REMOVE:
        out, n = re.subn(pattern, "", out, flags=re.S)
        if n != 1:
            raise RuntimeError(f"brax's replay page changed: no match for {pattern!r}")
    out, n = re.subn(_PAKO, lambda _: _inline(PAKO_JS.read_text()), out)
    if n != 1:
        raise RuntimeError("brax's replay page changed: it loads no pako script")

    def viewer(match: re.Match) -> str:
        body = match.group(1).replace("new Viewer(", "new BraxViewer.Viewer(")
        return _inline(VIEWER_JS.read_text()) + "\n    <script>" + body + "</script>"

    out, n = re.subn(_MODULE, viewer, out, flags=re.S)
    if n != 1:
        raise RuntimeError("brax's replay page changed: it starts no viewer module")
    page_only = re.sub(r"<script>.*?</script>", "", out, flags=re.S)  # the inlined scripts aside
    leftover = EXTERNAL.search(page_only)
    if leftover:
        raise RuntimeError(f"the replay page still refers outside itself: {leftover.group(0)!r}")
    return out


def render(sys, states) -> str:
    """A self-contained HTML replay of `states` (a list of Brax pipeline states) of `sys`."""
    from brax.io import html

    return self_contained(html.render(sys, states))
