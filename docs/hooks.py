"""mkdocs hooks: the command-line reference is generated from the argparse parser, so
that it cannot drift from the code (the one home of every option is ``cli.py``); the
docstrings' Sphinx roles (``:func:`x```) render as code; the maths (``$...$`` and
``$$...$$``, found by pymdownx.arithmatex) is converted to MathML at build time, so pages
render equations offline with no JavaScript; and a built page that still holds a template
hole (``{observation_tables}``), a raw role or unconverted TeX fails the build."""

from __future__ import annotations

import argparse
import contextlib
import io
import re
from pathlib import Path
from typing import Any

MARKER = "<!-- cli-reference -->"


def _help(parser: argparse.ArgumentParser) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        parser.print_help()
    return buf.getvalue()


def _cli_reference() -> str:
    from scara_fault.cli import build_parser

    parser = build_parser()
    parts = ["```text", _help(parser).rstrip(), "```"]
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        parts += ["", f"## `scara-fault {name}`", "", "```text", _help(p).rstrip(), "```"]
    return "\n".join(parts)


def on_page_markdown(markdown: str, page: Any, **kwargs: Any) -> str:
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, _cli_reference())
    if "<!-- readme -->" in markdown:  # the home page is the README (its links are relative to the repo root)
        readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
        markdown = markdown.replace("<!-- readme -->", readme.replace("](docs/", "]("))
    return markdown


_ROLE = re.compile(r":(?:class|func|meth|data|mod|attr|exc|obj):(?=<code>)")
_CODE = re.compile(r"<(code|pre)\b.*?</\1>", re.S)
_HOLE = re.compile(r"\{[a-z]+(?:_[a-z]+)+\}")
# pymdownx.arithmatex (generic mode) wraps each formula as \(...\) or \[...\].
_MATH = re.compile(r'<(span|div) class="arithmatex">\s*\\([(\[])(.*?)\\[)\]]\s*</\1>', re.S)


def _mathml(m: re.Match[str]) -> str:
    import html as html_lib

    from latex2mathml.converter import convert

    tex = html_lib.unescape(m.group(3))
    return convert(tex, display="block" if m.group(2) == "[" else "inline")


def on_page_content(html: str, page: Any, **kwargs: Any) -> str:
    html = _ROLE.sub("", html)  # :func:<code>x</code> -> <code>x</code>
    html = _MATH.sub(_mathml, html)
    text = _CODE.sub("", html)
    problems = [f"template hole {m.group(0)}" for m in _HOLE.finditer(text)]
    problems += [f"unconverted TeX {m.group(0)[:40]}" for m in re.finditer(r'class="arithmatex"|\\[(\[]', text)]
    problems += [f"raw role {m.group(0)}" for m in re.finditer(r":(?:class|func|meth|data|mod|attr):`?\w", text)]
    if problems:
        raise RuntimeError(f"{page.file.src_path}: {'; '.join(sorted(set(problems)))}")
    return html
