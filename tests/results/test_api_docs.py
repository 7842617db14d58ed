"""docs/api.md is what docs/gen_api.py makes of the current docstrings."""

import importlib.util
from pathlib import Path

GEN = Path(__file__).resolve().parents[2] / "docs" / "gen_api.py"


def test_api_md_is_up_to_date():
    spec = importlib.util.spec_from_file_location("gen_api", GEN)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = gen.render()
    assert "### `load_results(" in text and "### class `ExportConfig`" in text
    assert gen.API_MD.read_text() == text, "docs/api.md is out of date: run python docs/gen_api.py"
