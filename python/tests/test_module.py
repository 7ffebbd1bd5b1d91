"""The module itself: ids, the CPU check, stubs, and panics that never abort."""

import pathlib

import pytest

import pfmarl
from pfmarl import _isa, _native


def test_env_ids_cover_both_families_and_all_resolve():
    ids = pfmarl.env_ids()
    # rware registers four tiny -easy ids it cannot reset (queue longer than the shelves).
    assert len(ids) == len(set(ids)) == 1920 + 228 - 4
    assert "Foraging-2s-8x8-2p-2f-v3" in ids and "rware-tiny-2ag-v2" in ids
    for env_id in ids[::97]:
        pfmarl.parallel_env(env_id)


def test_the_cpu_check_knows_every_compiled_feature():
    compiled = set(_native.compiled_features())
    assert compiled <= set(_isa.CHECKED), compiled - set(_isa.CHECKED)
    assert _isa.missing() == []


def test_the_cpu_check_refuses_a_cpu_without_avx2(monkeypatch):
    flags = set(_isa.CHECKED.values()) - {"avx2", "fma"}
    assert _isa.missing(flags) == ["avx2", "fma"] or _isa.missing(flags) == []
    monkeypatch.setattr(_isa, "cpu_flags", lambda: flags)
    monkeypatch.setattr(_isa.platform, "machine", lambda: "x86_64")
    with pytest.raises(ImportError, match=r"lacks \(avx2, fma\)"):
        _isa.check()
    monkeypatch.setenv("PFMARL_SKIP_CPU_CHECK", "1")
    _isa.check()


def test_stubs_name_every_native_class_and_function():
    stub = (pathlib.Path(pfmarl.__file__).parent / "_native.pyi").read_text()
    for name in ["Env", "VectorEnv", "FilterBank", "Noise"]:
        assert f"class {name}:" in stub
        assert hasattr(_native, name)
    for name in ["env_ids", "compiled_features", "describe"]:
        assert f"def {name}(" in stub


def _stub_parameters(node):
    """The parameter names of a stub `def`, without `self`."""
    args = node.args
    return [a.arg for a in args.posonlyargs + args.args + args.kwonlyargs if a.arg != "self"]


def _native_parameters(obj):
    """The parameter names of a native callable, from PyO3's text signature."""
    signature = obj.__text_signature__.strip("()")
    names = [p.strip().split("=")[0].lstrip("*") for p in signature.split(",")]
    return [n for n in names if n and not n.startswith("$") and n != "/"]


def test_stubs_name_every_parameter_as_the_native_layer_does():
    # A keyword argument named as the stub says must reach the native call.
    import ast

    tree = ast.parse((pathlib.Path(pfmarl.__file__).parent / "_native.pyi").read_text())
    checked = 0
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            assert _stub_parameters(node) == _native_parameters(getattr(_native, node.name)), node.name
            checked += 1
        if not isinstance(node, ast.ClassDef):
            continue
        cls = getattr(_native, node.name)
        for method in node.body:
            if not isinstance(method, ast.FunctionDef):
                continue
            native = cls if method.name == "__init__" else getattr(cls, method.name)
            assert _stub_parameters(method) == _native_parameters(native), f"{node.name}.{method.name}"
            checked += 1
    assert checked >= 20, checked


def test_wrong_buffers_to_the_native_layer_are_value_errors():
    import numpy as np

    env = _native.Env("Foraging-8x8-2p-2f-v3")
    with pytest.raises(ValueError, match="obs has 3 values"):
        env.reset(1, np.zeros(3, np.float32), np.zeros((2, 6), bool))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.int64), np.zeros((2, 12), np.float32), np.zeros(2, np.float32), np.zeros((2, 6), bool))
    with pytest.raises(ValueError, match="C-contiguous"):
        env.reset(1, np.zeros((12, 2), np.float32).T, np.zeros((2, 6), bool))
