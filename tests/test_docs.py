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
