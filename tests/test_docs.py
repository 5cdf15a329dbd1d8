"""The documented defaults stay true: paper.toml equals the built-in scenario, README quickstart."""

import re
import tomllib
from pathlib import Path

import numpy as np

from jaxrobust import config

ROOT = Path(__file__).resolve().parents[1]


def test_paper_toml_is_the_builtin_default():
    doc = tomllib.loads((ROOT / "jaxrobust" / "scenarios" / "paper.toml").read_text())
    assert set(doc) == set(config.PAPER) - set()
    for sec, vals in config.PAPER.items():
        assert set(doc[sec]) == set(vals), sec
        for k, v in vals.items():
            if isinstance(v, (list, float, int)) and not isinstance(v, bool):
                np.testing.assert_allclose(np.asarray(doc[sec][k], float),
                                           np.asarray(v, float), err_msg=f"{sec}.{k}")
            else:
                assert doc[sec][k] == v, f"{sec}.{k}"
    # Every documented key is in the schema and resolves without error.
    config.resolve(doc)


def test_readme_quickstart_has_two_command_lines():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^##\s+Quickstart\s*$(.*?)(?=^##\s|\Z)", text, re.M | re.S)
    block = re.search(r"```bash\s*\n(.*?)```", m.group(1), re.S).group(1)
    lines = [l for l in block.splitlines() if l.strip() and not l.startswith("#")]
    assert len(lines) == 2
    assert "jaxrobust montecarlo" in lines[0] and "pytest" in lines[1]


def _section(name: str) -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(rf"^##\s+{re.escape(name)}\s*$(.*?)(?=^##\s|\Z)", text, re.M | re.S)
    assert m, name
    return m.group(1)


def test_readme_python_api_examples_run(tmp_path, monkeypatch):
    """The README's five Python API calls, executed in order in one namespace (as a script
    would), in a scratch folder; the run folder they write reads back."""
    blocks = re.findall(r"```python\s*\n(.*?)```", _section("Python API"), re.S)
    assert len(blocks) == 5
    for call in ("load_scenario", "scn.run()", "run_monte_carlo", "tune_gains", "read_results"):
        assert sum(call in b for b in blocks) == 1, call
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    for i, code in enumerate(blocks):
        exec(compile(code, f"README.md Python API example {i + 1}", "exec"), ns)
    # The examples' scenario is tests/test_tune.py's, so that the tuner's programs are built
    # once for both: tune.program keys them by scenario content, and conftest runs this test
    # on test_tune's worker (suite time).
    from test_tune import OVERRIDES
    assert {"simulation": ns["sim"], "initial": ns["init"]} == OVERRIDES
    run = ns["run"]
    assert run["samples"]["m_z_sup"].shape == (4,)
    assert (tmp_path / "runs" / "api_mc" / "report.md").is_file()


def test_public_surface_is_stated_and_lazy():
    import subprocess
    import sys

    import jaxrobust
    for name in jaxrobust.__all__:
        assert getattr(jaxrobust, name) is not None, name
    code = "import sys, jaxrobust; assert 'jax' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
