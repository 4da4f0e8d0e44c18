"""The hand-written sections of RESULTS.md (issue 21): no measured number, and the protocol's
constants equal the studies' configuration."""

import re
from pathlib import Path

from taskmp_drake.study import make_config

STUDIES_DIR = Path(__file__).resolve().parent.parent / "studies"
#: A measured-looking number: a decimal fraction or an exponent (integers name equations, tasks).
MEASURED = re.compile(r"(?<![\w.])\d+\.\d+(?:e[-+]?\d+)?|\d+e[-+]?\d+")


def _sets(text):
    return [m.group(1) for m in re.finditer(r"\{([0-9., ]+)\}", text)]


def test_handwritten_sections_carry_no_measured_number():
    header = (STUDIES_DIR / "RESULTS.header.md").read_text()
    footer = (STUDIES_DIR / "RESULTS.footer.md").read_text()
    grids = _sets(header)
    # the grids, and only the grids, carry decimal numbers; they must equal the configuration
    cfg = make_config("single")
    assert [float(x) for x in grids[0].split(",")] == cfg.reg_covar_grid
    assert [int(x) for x in grids[1].split(",")] == cfg.knn_grid
    assert make_config("combination").reg_covar_grid == cfg.reg_covar_grid
    stripped = header
    for g in grids:
        stripped = stripped.replace("{" + g + "}", "")
    assert MEASURED.findall(stripped) == []
    assert MEASURED.findall(footer) == []
    # the protocol's seed formula and defaults, as the configuration has them
    s = cfg.seeds(2)
    assert (s["train_seed"], s["validation_seed"], s["test_seed"]) == (7, 8, 9)  # 1000 s + 3 t + 1
    assert "1000 s + 3 t + 1" in header
    assert (cfg.n_train, cfg.n_validation, cfg.n_test) == (500, 100, 100)
    assert "500 training / 100 validation / 100 test" in header
    assert cfg.weight_fit == "via-exact" and cfg.selection_scope == "per-trial"
