import pytest

from taskmp_drake.registry import Registry


def test_register_decorator_get_and_errors():
    reg = Registry("widget")

    @reg.register("a")
    class A:
        pass

    reg.register("b", 2)
    assert reg.get("a") is A and reg["b"] == 2 and sorted(reg) == ["a", "b"]
    with pytest.raises(ValueError, match="registered already"):
        reg.register("a", 3)
    with pytest.raises(ValueError, match="registered already"):
        reg["b"] = 3
    with pytest.raises(ValueError, match=r"unknown widget 'c'; expected one of a, b"):
        reg.get("c")
    with pytest.raises(ValueError, match="non-empty string"):
        reg.register("", 1)


def test_lazy_entry_imported_on_get():
    reg = Registry("thing", {"join": "os.path:join"})
    import os.path

    assert reg["join"] == "os.path:join" and reg.get("join") is os.path.join


def test_get_with_an_explicit_default_is_dict_get():
    reg = Registry("widget", {"a": 1})
    assert reg.get("b", None) is None and reg.get("b", 0) == 0 and reg.get("a", None) == 1
