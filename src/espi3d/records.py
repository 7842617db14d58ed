"""One record of what is current: the options, inputs and outputs of every finished stage.

Every stage runner, whether started by ``espi3d run`` or by hand (``espi3d phase ...``), ends by
writing ``results/.stages/<stage>.json`` (atomically, after its outputs):

* ``config``: the stage's options as written (:func:`espi3d.options.to_mapping`);
* ``inputs``: each input file's identity, keyed by its path *relative* to the experiment (raw
  data) or to the results folder (earlier stages' outputs), so that a finished experiment that is
  moved or copied stays current;
* ``outputs``: each output file's identity at the time it was written, so that a truncated or
  replaced output makes the stage stale instead of being trusted.

An input may also be a :class:`TomlView`: ``experiment.toml`` as a stage reads it, without the
sections it does not use, so that stating the specimen region (``[shell]``, read only from the
displacement stage on) does not make the phase, the shape and the matching stale. An older record
of the whole file still counts as current while the file's bytes are unchanged.

A file's identity is its size and a BLAKE2 digest: of the whole file up to 64 MiB, and of 16
evenly spread 256 KiB blocks plus the size above that (checking a 1.3 GB frame stack then reads 4
MiB, not the whole file; any truncation or rewrite of a stack changes its size or its sampled
blocks, the HDF5 header included).

:func:`check` compares a record with the stage's options and current files and says, in one
line, why a stage is not current.
"""

from __future__ import annotations

import contextvars
import hashlib
import json
import os
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from . import __version__
from .io import atomic_write_text

__all__ = ["TomlView", "recorded", "describe_changes", "file_identity", "identities", "record_path", "write_record", "read_record", "check", "Check"]

_WHOLE_MAX = 64 << 20
_BLOCKS = 16
_BLOCK = 256 << 10


class TomlView(os.PathLike):
    """A TOML file as a stage reads it: every table but ``without``.

    Parameters
    ----------
    path : Path
        The file (``experiment.toml``).
    without : tuple of str
        Top-level tables the stage never reads (their edits leave it current).
    """

    def __init__(self, path, without: tuple[str, ...]):
        self.path = Path(path)
        self.without = tuple(without)

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __repr__(self) -> str:
        return f"TomlView({str(self.path)!r}, without={self.without!r})"

    def identity(self) -> list:
        """``["toml", digest]`` of the parsed tables other than ``without`` (the file's own identity
        when it does not parse: the experiment loader reports that)."""
        try:
            data = tomllib.loads(self.path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            return file_identity(self.path)
        kept = {k: v for k, v in data.items() if k not in self.without}
        text = json.dumps(kept, sort_keys=True, default=str, separators=(",", ":"))
        return ["toml", hashlib.blake2b(text.encode(), digest_size=16).hexdigest()]


def file_identity(path: Path) -> list:
    """``[size, digest]`` of a file (see the module docstring for the sampling of large files)."""
    if isinstance(path, TomlView):
        return path.identity()
    size = path.stat().st_size
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        if size <= _WHOLE_MAX:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        else:
            for i in range(_BLOCKS):
                f.seek((size - _BLOCK) * i // (_BLOCKS - 1))
                h.update(f.read(_BLOCK))
    return [size, h.hexdigest()]


def _files(paths: Iterable[Path]) -> list[Path]:
    out = []
    for p in paths:
        if isinstance(p, TomlView):
            if p.path.is_file():
                out.append(p)
            continue
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")))
        elif p.is_file():
            out.append(p)
    return out


def _key(path: Path, roots: Mapping[str, Path]) -> str:
    path = Path(os.fspath(path)).resolve()
    for label, root in roots.items():
        try:
            return f"{label}/{path.relative_to(Path(root).resolve()).as_posix()}"
        except ValueError:
            continue
    return str(path)


def identities(paths: Iterable[Path], roots: Mapping[str, Path]) -> dict[str, list]:
    """Relative key -> identity of every file under ``paths`` (folders are walked)."""
    return {_key(f, roots): file_identity(f) for f in _files(paths)}


def record_path(results_dir: Path, stage: str) -> Path:
    return Path(results_dir) / ".stages" / f"{stage}.json"


def _roots(experiment_root: Path | None, results_dir: Path) -> dict[str, Path]:
    # results/ first: it is usually inside the experiment folder.
    roots = {"results": Path(results_dir)}
    if experiment_root is not None:
        roots["experiment"] = Path(experiment_root)
    return roots


def write_record(results_dir: Path, stage: str, config: Mapping[str, Any], *, inputs: Iterable[Path],
                 outputs: Iterable[Path], experiment_root: Path | None = None, seconds: float | None = None,
                 started_by: str = "") -> Path:
    """Record that ``stage`` finished with ``config`` on ``inputs``, writing ``outputs``."""
    roots = _roots(experiment_root, results_dir)
    data = {
        "stage": stage,
        "config": dict(config),
        "inputs": identities(inputs, roots),
        "outputs": identities(outputs, roots),
        "seconds": seconds,
        "finished_unix": time.time(),
        "started_by": started_by,
        "espi3d_version": __version__,
        "pid": os.getpid(),
    }
    return atomic_write_text(record_path(results_dir, stage), json.dumps(data, indent=1, default=str))


def read_record(results_dir: Path, stage: str) -> dict | None:
    """The stage's record, or None when there is none (or it is unreadable)."""
    p = record_path(results_dir, stage)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("stage") == stage else None


def _diff(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, old value, new value) of every option that differs."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for k in sorted(set(old) | set(new)):
            out += _diff(old.get(k, "<absent>"), new.get(k, "<absent>"), f"{prefix}{k}.")
        return out
    return [] if old == new else [(prefix[:-1], old, new)]


def describe_changes(changes) -> str:
    """``"window 7 -> 5; spin True -> False"``."""
    return "; ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changes)


@dataclass(frozen=True)
class Check:
    """Whether a stage is current and, if not, why (``reason``, one line).

    ``config_changes`` lists (option, recorded value, requested value); ``files_ok`` is True when
    the inputs and the outputs are the recorded files, so that only the options differ.
    """

    current: bool
    reason: str
    config_changes: tuple = ()
    files_ok: bool = False
    inputs_changed: bool = False
    record: dict | None = None

    def __bool__(self) -> bool:
        return self.current


def check(results_dir: Path, stage: str, config: Mapping[str, Any], *, inputs: Iterable[Path],
          outputs: Iterable[Path], experiment_root: Path | None = None) -> Check:
    """Is ``stage`` current for these options and files?

    Current means: a record exists, made with the same options from inputs that have not changed,
    and every output is still the file that was written.
    """
    rec = read_record(results_dir, stage)
    if rec is None:
        return Check(False, "no record of a finished run")
    if not isinstance(rec.get("outputs"), dict) or not isinstance(rec.get("inputs"), dict):
        return Check(False, "the record was written by an older espi3d", record=rec)
    roots = _roots(experiment_root, results_dir)
    outputs = list(outputs)
    missing = [str(p) for p in outputs if not Path(p).exists()]
    if missing:
        return Check(False, f"output {missing[0]} is missing", record=rec)
    if rec.get("outputs") != identities(outputs, roots):
        return Check(False, "an output was changed or truncated since it was written", record=rec)
    inputs = list(inputs)
    now = identities(inputs, roots)
    before = rec.get("inputs", {})
    raw = {_key(p, roots): p.path for p in inputs if isinstance(p, TomlView)}
    changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k)
                     and not (k in raw and before.get(k) == file_identity(raw[k])))
    changes = tuple(_diff(rec.get("config", {}), dict(config)))
    if changed:
        return Check(False, f"input changed: {changed[0]}" + (f" (+{len(changed) - 1} more)" if len(changed) > 1 else ""),
                     changes, inputs_changed=True, record=rec)
    if changes:
        return Check(False, "options changed: " + describe_changes(changes), changes, files_ok=True, record=rec)
    return Check(True, "current", files_ok=True, record=rec)


_started_by: contextvars.ContextVar[str] = contextvars.ContextVar("espi3d_started_by", default="by hand")


def recorded(stage: str, *, inputs, outputs):
    """Decorate a stage runner so that every finished call writes the stage's record.

    ``inputs(exp, results_dir, **files)`` and ``outputs(exp, results_dir, **files)`` list the
    stage's files; ``files`` are the runner's keyword arguments other than ``overwrite`` and
    ``progress`` (for example the displacement stage's ``cameras_json``). The runner keeps its
    signature ``run_<stage>(experiment, results_dir=None, config=None, *, overwrite=False,
    progress=None, ...)``; ``results_dir`` defaults to the experiment's results folder and
    ``config`` to the runner's default.
    """
    import functools
    import inspect

    from .options import to_mapping

    def deco(fn):
        default_config = inspect.signature(fn).parameters["config"].default

        @functools.wraps(fn)
        def wrapper(exp, results_dir=None, config=None, **kw):
            from .faults import results_lock

            results = Path(results_dir) if results_dir is not None else Path(exp.results_dir)
            config = default_config if config is None else config
            t0 = time.perf_counter()
            with results_lock(results, f"espi3d {stage}"):
                res = fn(exp, results, config, **kw)
                files = {k: v for k, v in kw.items() if k not in ("overwrite", "progress")}
                write_record(results, stage, to_mapping(config), inputs=inputs(exp, results, **files),
                             outputs=outputs(exp, results, **files), experiment_root=getattr(exp, "root", None),
                             seconds=time.perf_counter() - t0, started_by=_started_by.get())
            return res

        wrapper.stage_inputs = inputs
        wrapper.stage_outputs = outputs
        return wrapper

    return deco
