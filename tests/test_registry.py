"""Registry behaviour and its error messages (the wording a user reads)."""

import uuid

import pytest
from torch import nn

from nsmae.errors import BuildError, RegistryError
from nsmae.registry import FUNCTIONS, MODELS, Registry


def _name(stem: str) -> str:
    return f"{stem}_{uuid.uuid4().hex[:8]}"


def test_register_as_decorator_call_and_alias():
    reg = Registry("THINGS")

    @reg.register_module()
    class Alpha:
        def __init__(self, a=1):
            self.a = a

    class Beta:
        pass

    reg.register_module(module=Beta)
    reg.register_module(name=["Gamma", "G"], module=Beta)
    assert reg.get("Alpha") is Alpha and reg.get("Beta") is Beta
    assert reg.get("Gamma") is Beta and reg.get("G") is Beta
    assert "Alpha" in reg and len(reg) == 4
    assert reg.build(dict(type="Alpha", a=3)).a == 3
    assert reg.build(dict(type=Alpha), default_args=dict(a=5)).a == 5  # a class object as type
    assert reg.build(dict(type="Alpha", a=2), default_args=dict(a=5)).a == 2  # cfg wins over defaults
    assert reg.build(None) is None


def test_decorator_without_parentheses_is_explained():
    reg = Registry("THINGS")
    with pytest.raises(RegistryError, match=r"must be called: write @THINGS.register_module\(\)"):

        @reg.register_module
        class Oops:
            pass


def test_duplicate_name_names_both_classes():
    reg = Registry("THINGS")

    @reg.register_module(name="Dup")
    class First:
        pass

    class Second:
        pass

    with pytest.raises(RegistryError, match=r"'Dup' is already registered by .*First.*Second"):
        reg.register_module(name="Dup", module=Second)
    reg.register_module(name="Dup", module=First)  # the same object again is harmless
    reg.register_module(name="Dup", force=True, module=Second)
    assert reg.get("Dup") is Second


def test_unknown_type_names_registry_path_close_matches_and_custom_imports():
    name = _name("ResNetLike")

    @MODELS.register_module(name=name)
    class _R(nn.Module):
        pass

    typo = name[:-1]  # one character short: a close match
    with pytest.raises(RegistryError) as info:
        MODELS.build(dict(type=typo), path="model.img_backbone")
    msg = str(info.value)
    assert "MODELS" in msg and f"'{typo}'" in msg
    assert "model.img_backbone" in msg
    assert f"Did you mean '{name}'" in msg
    assert "custom_imports" in msg


def test_wrong_argument_names_class_key_and_accepted_keys():
    reg = Registry("THINGS")

    @reg.register_module()
    class Encoder:
        def __init__(self, depth, channels=64, *, norm="bn"):
            pass

    with pytest.raises(BuildError, match=r"Encoder at config path model.enc got unexpected argument 'depht' "
                                         r"\(did you mean 'depth'\?\); it accepts: depth, channels, norm"):
        reg.build(dict(type="Encoder", depht=3), path="model.enc")
    with pytest.raises(BuildError, match=r"missing required argument 'depth'"):
        reg.build(dict(type="Encoder"), path="model.enc")
    with pytest.raises(BuildError, match=r"config at model.enc has no 'type' key"):
        reg.build(dict(depth=3), path="model.enc")


def test_constructor_error_gets_path_and_keeps_cause():
    reg = Registry("THINGS")

    @reg.register_module()
    class Fragile:
        def __init__(self, x):
            raise ValueError(f"x={x} is not allowed")

    with pytest.raises(BuildError, match=r"building Fragile at config path model.head failed: ValueError: x=3") as info:
        reg.build(dict(type="Fragile", x=3), path="model.head")
    assert isinstance(info.value.__cause__, ValueError)
    assert type(info.value) is BuildError  # never re-typed as type(e)(...)


def test_nested_build_reports_deepest_path():
    reg = Registry("THINGS")

    @reg.register_module()
    class Inner:
        def __init__(self, k):
            raise RuntimeError("inner broke")

    @reg.register_module()
    class Outer:
        def __init__(self, inner):
            self.inner = reg.build(inner)  # a plain dict: its path comes from the build stack

    with pytest.raises(BuildError, match=r"Inner at config path model.<dict> failed: RuntimeError: inner broke"):
        reg.build(dict(type="Outer", inner=dict(type="Inner", k=1)), path="model")


def test_functions_registry_has_default_collate():
    import nsmae.runner.data  # noqa: F401  (registers default_collate)

    assert callable(FUNCTIONS.get("default_collate"))
