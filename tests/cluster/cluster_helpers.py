"""Helpers of the cluster tests (a unique module name): the commands, the stages run, a copy, a worker killer."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

#: The stages the default tests run: the chain to displacement.h5 (strain, exports and the report
#: take minutes on a loaded two-core machine; the slow test runs them all).
STAGES = ("phase", "shape", "matching", "displacement")


def espi3d(*args, **kw):
    """Run the ``espi3d`` command in a subprocess."""
    return subprocess.run([sys.executable, "-m", "espi3d.cli", *map(str, args)], capture_output=True, text=True, **kw)


#: ``espi3d`` with ``batch`` registered (whether or not espi3d.cli lists it yet).
_MAIN = ("import sys; from espi3d import cli, batch_cli; "
         "cli.COMMAND_MODULES += () if batch_cli in cli.COMMAND_MODULES else (batch_cli,); sys.exit(cli.main())")


def espi3d_batch(*args, **kw):
    """Run ``espi3d batch`` in a subprocess."""
    return subprocess.run([sys.executable, "-c", _MAIN, "batch", *map(str, args)], capture_output=True, text=True, **kw)


def truth_config():
    from espi3d.pipeline import RunConfig

    return dataclasses.replace(RunConfig(), shape_from="truth")


def copy_experiment(src, dst):
    """A copy of an experiment without its results."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("results"))
    return dst


class KillOnce(WorkerPlugin):
    """SIGKILL the worker ``delay_s`` after a task whose key starts with ``prefix`` begins, the first time only.

    With ``watch`` (a glob), the kill waits (up to 60 s) until a file matching it exists, e.g. the
    task's temporary output, so that the task is surely killed in the middle of its work however
    fast it has become.
    """

    name = "kill-once"

    def __init__(self, prefix: str, marker: Path, delay_s: float, watch: str | None = None):
        self.prefix, self.marker, self.delay_s, self.watch = prefix, Path(marker), delay_s, watch

    def setup(self, worker):
        self.worker = worker

    def transition(self, key, start, finish, **kwargs):
        if finish != "executing" or not str(key).startswith(self.prefix):
            return
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # exactly one worker, once
        except FileExistsError:
            return
        os.write(fd, f"{key} {os.getpid()}\n".encode())
        os.close(fd)

        def kill():
            if self.watch:
                import glob

                t_end = time.monotonic() + 60.0
                while not glob.glob(self.watch) and time.monotonic() < t_end:
                    time.sleep(0.005)
            Path(f"{self.marker}.killed").write_text(f"{os.getpid()}\n")
            os.kill(os.getpid(), signal.SIGKILL)

        threading.Timer(self.delay_s, kill).start()
