"""A stage is current only with the same configuration and unchanged inputs."""

import os
from dataclasses import dataclass

from espi3d.pipeline import _record, stage_is_current


@dataclass(frozen=True)
class Cfg:
    window: int = 5


def test_stage_record_tracks_config_inputs_and_outputs(tmp_path):
    inp = tmp_path / "in.txt"
    inp.write_text("a")
    out = tmp_path / "out.txt"
    assert not stage_is_current(tmp_path, "x", Cfg(), [inp], [out])
    out.write_text("result")
    _record(tmp_path, "x", Cfg(), [inp], [out], 1.0)
    assert stage_is_current(tmp_path, "x", Cfg(), [inp], [out])
    assert not stage_is_current(tmp_path, "x", Cfg(window=7), [inp], [out])  # other configuration
    st = inp.stat()
    os.utime(inp, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # input touched
    assert not stage_is_current(tmp_path, "x", Cfg(), [inp], [out])
    _record(tmp_path, "x", Cfg(), [inp], [out], 1.0)
    assert stage_is_current(tmp_path, "x", Cfg(), [inp], [out])
    out.unlink()  # output lost
    assert not stage_is_current(tmp_path, "x", Cfg(), [inp], [out])
