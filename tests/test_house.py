"""The house rules that keep the package readable: no module over 700 lines, no function over 100
(measured as ``tools/house_metrics.py`` does), and the registries are the extension mechanism."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _house_metrics():
    spec = importlib.util.spec_from_file_location("house_metrics", ROOT / "tools" / "house_metrics.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_no_module_over_700_lines_and_no_function_over_100():
    modules, functions = _house_metrics().offenders(ROOT / "taskmp_drake")
    assert modules == [] and functions == [], (modules, functions)


def test_every_extension_kind_is_a_registry():
    from taskmp_drake.arm_models import ARM_MODELS
    from taskmp_drake.gate_registry import GATES
    from taskmp_drake.registry import Registry
    from taskmp_drake.study.registry import STUDIES
    from taskmp_drake.subtask_demos import DEMONSTRATORS
    from taskmp_drake.tasks import TASKS

    for reg in (ARM_MODELS, GATES, STUDIES, DEMONSTRATORS, TASKS):
        assert isinstance(reg, Registry) and len(reg) > 0
