"""The small study every study test starts from (imported by the tests beside it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.errors import ConfigError
from orchestrator.study import Study, parse_study

SRC = Path("studies/t.yaml")
BASE = {"name": "t", "base": {"preset": "tiny"}, "seeds": [0, 1], "baseline": "a",
        "rows": {"a": {"loss.euc_weight": 0}, "b": {"loss.euc_weight": 1}}}


def parse(**changes) -> Study:
    return parse_study({**BASE, **changes}, path=SRC)


def error(**changes) -> str:
    with pytest.raises(ConfigError) as err:
        parse(**changes)
    msg = str(err.value)
    assert "\n" not in msg and str(SRC) in msg  # one line, names the file
    return msg
