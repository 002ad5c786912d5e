"""The README's Python snippets run as written: each block in a fresh namespace, in a
temporary directory (they write run.h5 and snap.dump)."""
import os
import re

import pytest

pytestmark = pytest.mark.slow  # ~55 s: a chute build, three short runs and a restitution fit

README = os.path.join(os.path.dirname(__file__), "..", "README.md")


def python_blocks():
    with open(README) as f:
        return re.findall(r"```python\n(.*?)```", f.read(), re.S)


def test_readme_python_snippets_run(tmp_path, monkeypatch, capsys):
    blocks = python_blocks()
    assert len(blocks) == 3  # library use, chutes, calibration
    monkeypatch.chdir(tmp_path)
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i + 1}", "exec"), {"__name__": "readme"})
    out = capsys.readouterr().out
    assert "<v_x> after 1 tau" in out and "d<v_x>/d mu 0.1 tau later" in out
    assert "{'gamma_n': 272.53" in out and "True {'gamma_n': True}" in out  # the calibration snippet's fit
    assert os.path.getsize("run.h5") > 0 and os.path.getsize("snap.dump") > 0
