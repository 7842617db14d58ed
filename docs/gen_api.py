"""Generate docs/api.md, the API reference of espi3d's public modules, from their docstrings.

Run ``python docs/gen_api.py`` after changing a public docstring or signature; the test
``tests/results/test_api_docs.py`` fails while the committed docs/api.md differs from what this
script writes. ``python docs/gen_api.py --check`` exits 1 when it is out of date.

What is documented: every name in a module's ``__all__`` (functions, classes with their public
methods and properties, dataclass fields with their attribute docstrings). numpydoc sections
become bold headings and parameter lists, ``Examples`` become Python code blocks.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import sys
import textwrap
from pathlib import Path

#: The modules of the reference, in the order a script uses them.
MODULES = ("espi3d.results", "espi3d.export", "espi3d.errors")

API_MD = Path(__file__).resolve().parent / "api.md"

_SECTIONS = {"Parameters", "Returns", "Yields", "Raises", "Attributes", "Examples", "Notes", "References", "See Also", "Warns"}


class _Shown:
    """A default value shown by a fixed text (a dataclass instance as ``Name()``)."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self) -> str:
        return self.text


def _signature(obj) -> str:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(...)"
    params = []
    for p in sig.parameters.values():
        d = p.default
        if dataclasses.is_dataclass(d) and not isinstance(d, type) and d == type(d)():
            p = p.replace(default=_Shown(f"{type(d).__name__}()"))
        params.append(p)
    return str(sig.replace(parameters=params))


def _markdown(doc: str | None) -> str:
    """numpydoc text -> Markdown: section titles bold, parameters as a list, Examples as code."""
    if not doc:
        return ""
    lines = inspect.cleandoc(doc).splitlines()
    out: list[str] = []
    section = None
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() in _SECTIONS and nxt.strip() and set(nxt.strip()) == {"-"}:
            if section == "Examples":
                out.append("```")
            section = line.strip()
            out += ["", f"**{section}**", ""]
            if section == "Examples":
                out.append("```python")
            i += 2
            continue
        if section == "Examples":
            out.append(line)
        elif section in ("Parameters", "Returns", "Yields", "Raises", "Attributes", "Warns", "See Also"):
            if line and not line.startswith(" "):
                name, _, kind = line.partition(" : ")
                out.append(f"- `{name.strip()}`" + (f" ({kind.strip()})" if kind else ""))
            elif line.strip():
                out.append(f"  {line.strip()}")
        else:
            out.append(line)
        i += 1
    if section == "Examples":
        out.append("```")
    return "\n".join(out).strip() + "\n"


def _field_docs(cls) -> dict[str, str]:
    """Attribute docstrings of a dataclass's fields (the string literal under each field)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def _class(name: str, cls) -> list[str]:
    out = [f"### class `{name}`", ""]
    if dataclasses.is_dataclass(cls):
        out += ["```python", f"{name}{_signature(cls)}", "```", ""]
    out.append(_markdown(cls.__doc__))
    if dataclasses.is_dataclass(cls):
        docs = _field_docs(cls)
        out += ["**Fields**", ""]
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else None
            text = docs.get(f.name, "")
            shown = f" = `{default!r}`" if default is not None else ""
            out.append(f"- `{f.name}`{shown}" + (f": {text}" if text else ""))
        out.append("")
    members = []
    for attr, value in vars(cls).items():
        if attr.startswith("_") or (dataclasses.is_dataclass(cls) and attr in {f.name for f in dataclasses.fields(cls)}):
            continue
        members.append((attr, value))
    for attr, value in members:
        if isinstance(value, (property, getattr(__import__("functools"), "cached_property"))):
            doc = (value.__doc__ or "").strip().splitlines()
            out.append(f"- **`.{attr}`** — {doc[0] if doc else ''}")
    methods = [(a, v) for a, v in members if inspect.isfunction(v)]
    if any(isinstance(v, (property,)) or type(v).__name__ == "cached_property" for _, v in members):
        out.append("")
    for attr, fn in methods:
        out += [f"#### `{name}.{attr}{_signature(fn)}`", "", _markdown(fn.__doc__)]
    return out


def render() -> str:
    """The text of docs/api.md."""
    parts = [
        "# API reference",
        "",
        "Generated from the docstrings by `python docs/gen_api.py`; do not edit by hand.",
        "A worked example that uses this API is docs/example.py; the exports are described in docs/exports.md.",
        "",
    ]
    for modname in MODULES:
        mod = importlib.import_module(modname)
        parts += [f"## `{modname}`", "", _markdown(mod.__doc__), ""]
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            if inspect.isclass(obj):
                parts += _class(name, obj)
            elif callable(obj):
                parts += [f"### `{name}{_signature(obj)}`", "", _markdown(obj.__doc__)]
            else:
                parts += [f"### `{name}`", "", f"`{obj!r}`", ""]
    text = "\n".join(parts)
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text.rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if docs/api.md is out of date instead of writing it")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        ok = API_MD.exists() and API_MD.read_text() == text
        print("docs/api.md is up to date" if ok else "docs/api.md is out of date: run python docs/gen_api.py")
        return 0 if ok else 1
    API_MD.write_text(text)
    print(f"wrote {API_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
