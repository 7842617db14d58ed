"""Stage options in one place: a frozen dataclass gives the CLI flags, the TOML keys and the record.

Every stage's options are one frozen dataclass (``PhaseConfig``, ``ShapeConfig``, ...) whose fields
are typed, carry their default once and a one-line description (a docstring under the field, or a
trailing comment). This module derives everything else from it, so that an option is declared
once:

* :func:`add_arguments` adds ``--field-name`` flags to an argparse parser (help text and default
  from the field, ``--flag/--no-flag`` for booleans, ``none`` for optional values, nested option
  groups as ``--group.field``); :func:`from_args` builds the config from the parsed flags;
* :func:`from_mapping` builds a config from a TOML table (``espi3d run --config run.toml``) and
  rejects a key that the dataclass does not have (a key removed in a newer version, or misspelt)
  with one line naming it; :func:`to_mapping` is the inverse, used for ``--print-config`` and for
  the stage records.

argparse is used rather than a CLI generator such as tyro because the commands also take
positional arguments and flags that are not options of a stage (``--out``, ``--json``), and
because the same field descriptions feed the TOML reader and the records.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize
import types
import typing
from pathlib import Path
from typing import Any, Mapping

from .errors import Espi3dError

__all__ = [
    "ConfigError",
    "field_docs",
    "add_arguments",
    "from_args",
    "from_mapping",
    "to_mapping",
    "build",
    "to_toml",
]


class ConfigError(Espi3dError):
    """An option that does not exist, has the wrong type or an invalid value (one line)."""


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """The one-line description of each field of a dataclass, from its source.

    A string literal right under a field (attribute docstring) wins; otherwise the comment on the
    field's line. Only the first sentence-line is kept for help texts.
    """
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    body = ast.parse(src).body[0].body
    docs = {}
    for i, node in enumerate(body):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        nxt = body[i + 1] if i + 1 < len(body) else None
        if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant) \
                and isinstance(nxt.value.value, str):
            text = " ".join(nxt.value.value.split())
        else:
            text = comments.get(node.end_lineno, "")
        docs[node.target.id] = text
    return docs


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _base_type(tp) -> tuple[Any, bool]:
    """(scalar type, optional) of a field annotation such as ``float | None``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
        return str, True
    return tp, False


def _parse_scalar(tp, optional: bool):
    def parse(text: str):
        if optional and text.lower() in ("none", "null", ""):
            return None
        if tp is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
        if tp in (int, float, str):
            try:
                return tp(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected {tp.__name__}, got {text!r}") from None
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            conv = args[0] if args and args[0] is not Ellipsis else float
            try:
                return tuple(conv(x.strip()) for x in text.split(",") if x.strip())
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected {conv.__name__} values separated by commas, got {text!r}") from None
        return text

    parse.__name__ = getattr(tp, "__name__", "value")
    return parse


def _flag(prefix: str, name: str) -> str:
    return "--" + (prefix + "." if prefix else "") + name.replace("_", "-")


def _dest(prefix: str, name: str) -> str:
    return "cfg:" + (prefix + "." if prefix else "") + name


def add_arguments(parser: argparse.ArgumentParser, cls, *, prefix: str = "", exclude=(), title=None,
                  aliases: Mapping[str, tuple[str, ...]] | None = None) -> None:
    """Add one flag per field of the dataclass ``cls`` (recursing into nested option dataclasses).

    Flags default to "not given" (``argparse.SUPPRESS``), so that :func:`from_args` changes only
    what was typed; the help text shows the field's default. ``aliases`` maps a field name to
    further flags for it (a shorter name a command has always had, e.g. ``--format``).
    """
    aliases = aliases or {}
    defaults = cls()
    hints = _hints(cls)
    docs = field_docs(cls)
    group = parser.add_argument_group(title or (f"{prefix} options" if prefix else "options of the stage"))
    for f in dataclasses.fields(cls):
        if f.name in exclude or f.name.startswith("_"):
            continue
        value = getattr(defaults, f.name)
        tp, optional = _base_type(hints[f.name])
        if dataclasses.is_dataclass(tp):
            add_arguments(parser, tp, prefix=(prefix + "." if prefix else "") + f.name,
                          title=f"{f.name}: {docs.get(f.name, '')}".rstrip(": "))
            continue
        text = docs.get(f.name, "") or f.name
        text = text.replace("%", "%%")
        kw: dict[str, Any] = dict(dest=_dest(prefix, f.name), default=argparse.SUPPRESS)
        flags = [_flag(prefix, f.name), *aliases.get(f.name, ())]
        if tp is bool and not optional:
            group.add_argument(*flags, action=argparse.BooleanOptionalAction,
                               help=f"{text} (default: {'yes' if value else 'no'})", **kw)
            continue
        metavar = {int: "N", float: "X", str: "TEXT"}.get(tp, "A,B,..." if typing.get_origin(tp) is tuple else "VALUE")
        shown = "none" if value is None else ",".join(map(str, value)) if isinstance(value, tuple) else value
        group.add_argument(*flags, type=_parse_scalar(tp, optional), metavar=metavar,
                           help=f"{text} (default: {shown})", **kw)


def _given(args: argparse.Namespace) -> dict[str, Any]:
    return {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:")}


def from_args(cls, args: argparse.Namespace, base=None, *, source: str = "command line"):
    """``base`` (default ``cls()``) with the fields given as flags replaced."""
    nested: dict[str, Any] = {}
    for dotted, value in _given(args).items():
        node = nested
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return from_mapping(cls, nested, base=base, source=source)


def _check_value(tp, optional: bool, value, where: str):
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where}: may not be none")
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typing.get_origin(tp) is tuple and isinstance(value, (list, tuple)):
        return tuple(value)
    if tp in (int, float, str, bool) and not isinstance(value, tp) or (tp is int and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def from_mapping(cls, data: Mapping[str, Any], base=None, *, source: str = "config"):
    """A ``cls`` from a (nested) mapping such as a TOML table; unknown keys are one-line errors.

    Parameters
    ----------
    cls : dataclass type
    data : mapping
        Field name -> value; nested option groups as nested mappings.
    base : cls instance, optional
        Values for the fields not in ``data`` (default ``cls()``).
    source : str
        Where ``data`` came from (a file name and table), for the error messages.

    Raises
    ------
    ConfigError
        A key that ``cls`` does not have, a value of the wrong type, or one that the config's own
        checks (``__post_init__``) reject.
    """
    base = cls() if base is None else base
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    changes = {}
    for key, value in data.items():
        if key not in names:
            close = sorted(n for n in names if n.split("_")[0] == str(key).split("_")[0])
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"{source}: unknown option {key!r} for {cls.__name__}: it was removed or is "
                              f"misspelt{hint}")
        tp, optional = _base_type(hints[key])
        where = f"{source}: {key}"
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{where}: expected a table of {tp.__name__} options, got {value!r}")
            changes[key] = from_mapping(tp, value, base=getattr(base, key), source=f"{source}.{key}")
        else:
            changes[key] = _check_value(tp, optional, value, where)
    try:
        return dataclasses.replace(base, **changes)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{source}: {exc}") from None


def to_mapping(cfg) -> dict[str, Any]:
    """The config as a plain nested dict (tuples as lists), as written to TOML and records."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return plain(cfg)


def build(cls, *, config_file: Mapping[str, Any] | None = None, args: argparse.Namespace | None = None,
          source: str = "config"):
    """Defaults, then a config file's table, then the command line's flags."""
    cfg = from_mapping(cls, config_file or {}, source=source)
    if args is not None:
        cfg = from_args(cls, args, base=cfg)
    return cfg


def to_toml(tables: Mapping[str, Any]) -> str:
    """TOML text of nested tables (None values are written as comments: TOML has no null)."""
    import tomli_w

    def drop_none(d, path):
        out, notes = {}, []
        for k, v in d.items():
            if v is None:
                notes.append(f"# {'.'.join(path + [k])} = none (the default: decided from the data)")
            elif isinstance(v, Mapping):
                sub, sub_notes = drop_none(v, path + [k])
                out[k] = sub
                notes.extend(sub_notes)
            else:
                out[k] = v
        return out, notes

    clean, notes = drop_none(dict(tables), [])
    text = tomli_w.dumps(clean)
    if notes:
        text += "\n# Options left to their automatic default:\n" + "\n".join(notes) + "\n"
    return text
