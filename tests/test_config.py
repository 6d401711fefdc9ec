"""Tests of nsmae.config: loading, _base_ merging, overrides, dumping, custom_imports.

Every expected value is written out by hand from the config text in the test.
"""

import copy
import math
import os.path
import pickle
import queue
import sys
import textwrap
import uuid
from fractions import Fraction

import pytest

from nsmae.config import CliValue, Config, ConfigDict, parse_cfg_options
from nsmae.errors import BuildError, ConfigError, RegistryError
from nsmae.registry import MODELS


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def isolated_imports(monkeypatch):
    """Undo what custom_imports does to sys.path, sys.modules and the global MODELS registry."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.setattr(MODELS, "_module_dict", dict(MODELS._module_dict))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        del sys.modules[name]


# ------------------------------------------------------------------- ConfigDict
def make_cfg():
    return Config(
        dict(
            model=dict(
                type="Detector",
                img_backbone=dict(type="ResNet", depth=50),
                render_heads=[dict(type="Rgb", loss=dict(weight=1.0)), dict(type="Depth")],
                pair=(dict(a=1), 2),
            ),
            work_dir="runs/x",
        )
    )


def test_attribute_and_item_access():
    cfg = make_cfg()
    assert cfg.model.img_backbone.type == "ResNet"
    assert cfg["model"]["img_backbone"]["depth"] == 50
    assert cfg.model["render_heads"][0].loss.weight == 1.0
    assert "model" in cfg and "nope" not in cfg
    assert cfg.get("nope", 7) == 7
    assert list(cfg.keys()) == ["model", "work_dir"]
    cfg.model.img_backbone.depth = 101
    assert cfg["model"]["img_backbone"]["depth"] == 101
    cfg.work_dir = "runs/y"
    assert cfg["work_dir"] == "runs/y"
    cfg.model.neck = dict(type="FPN")
    assert cfg.model.neck.type == "FPN" and cfg.model.neck._cfg_path == "model.neck"


def test_config_paths():
    cfg = make_cfg()
    assert cfg.model._cfg_path == "model"
    assert cfg.model.img_backbone._cfg_path == "model.img_backbone"
    assert cfg.model.render_heads[0]._cfg_path == "model.render_heads[0]"
    assert cfg.model.render_heads[1]._cfg_path == "model.render_heads[1]"
    assert cfg.model.render_heads[0].loss._cfg_path == "model.render_heads[0].loss"
    assert cfg.model.pair[0]._cfg_path == "model.pair[0]"
    assert isinstance(cfg.model.pair, tuple)


def test_path_is_not_an_item():
    d = ConfigDict(a=dict(b=1))
    assert list(d.a) == ["b"]
    assert d == {"a": {"b": 1}} and d.a == {"b": 1}
    assert "_cfg_path" not in repr(d)
    assert d.to_dict() == {"a": {"b": 1}}
    assert type(d.to_dict()) is dict and type(d.to_dict()["a"]) is dict


def test_to_dict_is_plain():
    plain = make_cfg().to_dict()
    assert type(plain["model"]["render_heads"][0]["loss"]) is dict
    assert type(plain["model"]["render_heads"]) is list
    assert type(plain["model"]["pair"]) is tuple and type(plain["model"]["pair"][0]) is dict


def test_missing_attribute_names_key_path_and_keys():
    cfg = make_cfg()
    with pytest.raises(AttributeError, match=r"model\.img_backbon'.*Did you mean 'img_backbone'.*'render_heads'"):
        _ = cfg.model.img_backbon
    assert not hasattr(cfg.model, "neck")
    with pytest.raises(AttributeError, match="'nope'"):
        _ = cfg.nope


def test_copies_keep_paths():
    cfg = make_cfg()
    deep = copy.deepcopy(cfg)
    assert deep.model.render_heads[0].loss._cfg_path == "model.render_heads[0].loss"
    deep.model.img_backbone.depth = 18
    assert cfg.model.img_backbone.depth == 50
    shallow = cfg.model.copy()
    assert isinstance(shallow, ConfigDict) and shallow._cfg_path == "model"
    assert shallow.img_backbone is cfg.model.img_backbone
    assert copy.copy(cfg.model.img_backbone)._cfg_path == "model.img_backbone"
    unpickled = pickle.loads(pickle.dumps(cfg))
    assert unpickled.model.render_heads[1]._cfg_path == "model.render_heads[1]"
    assert unpickled.to_dict() == cfg.to_dict()


def test_update_converts_nested_dicts():
    d = ConfigDict()
    d.update(model=dict(backbone=dict(depth=1)))
    d.setdefault("data", dict(root="x"))
    assert d.model.backbone.depth == 1 and d.model.backbone._cfg_path == "model.backbone"
    assert d.data.root == "x"


# -------------------------------------------------------------------- loading
def test_top_level_names_that_are_not_keys(tmp_path):
    path = write(
        tmp_path / "cfg.py",
        """
        import math
        from os import path as osp
        from collections import OrderedDict

        def helper(x):
            return x * 2

        class Local:
            pass

        _scratch = 5
        radius = helper(_scratch)
        angle = math.pi
        """,
    )
    cfg = Config.fromfile(path)
    assert cfg.to_dict() == {"radius": 10, "angle": math.pi}
    assert cfg.filename == str(path)
    assert "radius = helper(_scratch)" in cfg.text


def test_base_chain_three_deep(tmp_path):
    # exp/a.py -> _base_/b.py -> _base_/c.py, bases referenced relative to each file.
    write(
        tmp_path / "_base_" / "c.py",
        """
        voxel_size = 0.2
        model = dict(
            type='Detector',
            img_backbone=dict(type='ResNet', depth=18, norm='BN'),
            heads=[1, 2, 3],
            fuser=dict(type='Conv', channels=64),
        )
        optimizer = dict(type='AdamW', lr=1e-3)
        """,
    )
    write(
        tmp_path / "_base_" / "b.py",
        """
        _base_ = 'c.py'
        model = dict(img_backbone=dict(depth=34), heads=[9])
        """,
    )
    path = write(
        tmp_path / "exp" / "a.py",
        """
        _base_ = ['../_base_/b.py']
        model = dict(
            img_backbone=dict(_delete_=True, type='Swin', embed_dim=96),
            fuser=dict(channels=128),
            voxel=voxel_size * 2,
        )
        point_cloud_range = [-voxel_size, 0.0]
        """,
    )
    cfg = Config.fromfile(path)
    assert cfg.to_dict() == {
        "voxel_size": 0.2,
        "model": {
            "type": "Detector",
            "img_backbone": {"type": "Swin", "embed_dim": 96},
            "heads": [9],
            "fuser": {"type": "Conv", "channels": 128},
            "voxel": 0.4,
        },
        "optimizer": {"type": "AdamW", "lr": 1e-3},
        "point_cloud_range": [-0.2, 0.0],
    }
    assert cfg.model.fuser._cfg_path == "model.fuser"
    assert "_base_" not in cfg
    assert "depth=34" in cfg.text and "optimizer = dict" in cfg.text  # every file's source, for the log


def test_child_overrides_a_base_variable_and_changes_one_in_place(tmp_path):
    write(
        tmp_path / "base.py",
        """
        voxel_size = 0.2
        train_pipeline = [dict(type='Load')]
        test_pipeline = [dict(type='Load')]
        """,
    )
    path = write(
        tmp_path / "child.py",
        """
        _base_ = 'base.py'
        voxel_size = 0.1
        train_pipeline.append(dict(type='Flip'))
        grid = [voxel_size] * 2
        """,
    )
    cfg = Config.fromfile(path)
    assert cfg.voxel_size == 0.1
    assert cfg.train_pipeline == [{"type": "Load"}, {"type": "Flip"}]
    assert cfg.test_pipeline == [{"type": "Load"}]
    assert cfg.grid == [0.1, 0.1]


def test_base_values_injected_as_copies(tmp_path):
    write(tmp_path / "base.py", "model = dict(depth=18)\n")
    write(tmp_path / "child1.py", "_base_ = 'base.py'\nmodel['depth'] = 50\n")
    write(tmp_path / "child2.py", "_base_ = 'base.py'\nx = model.depth\n")
    assert Config.fromfile(tmp_path / "child1.py").model.depth == 50
    assert Config.fromfile(tmp_path / "child2.py").to_dict() == {"model": {"depth": 18}, "x": 18}


def test_child_deleting_from_a_base_dict_in_place(tmp_path):
    write(tmp_path / "base.py", "model = dict(type='Det', fuser=dict(type='Conv'), neck=None)\n")
    path = write(tmp_path / "child.py", "_base_ = 'base.py'\ndel model['fuser']\nmodel.neck = 'FPN'\n")
    assert Config.fromfile(path).to_dict() == {"model": {"type": "Det", "neck": "FPN"}}


def test_delete_without_base_is_dropped(tmp_path):
    path = write(tmp_path / "cfg.py", "model = dict(_delete_=True, type='A', heads=[dict(_delete_=True, x=1)])\n")
    assert Config.fromfile(path).to_dict() == {"model": {"type": "A", "heads": [{"x": 1}]}}


def test_sibling_bases_sharing_a_key(tmp_path):
    write(tmp_path / "one.py", "model = dict(a=1)\nlr = 0.1\n")
    write(tmp_path / "two.py", "lr = 0.2\n")
    path = write(tmp_path / "child.py", "_base_ = ['one.py', 'two.py']\n")
    with pytest.raises(ConfigError, match=r"'lr' is defined differently by two of its bases.*one\.py.*two\.py"):
        Config.fromfile(path)


def test_one_base_reached_by_two_paths(tmp_path):
    # a dataset base and a model base that both inherit the shared geometry (diamond inheritance)
    write(tmp_path / "geometry.py", "voxel = [0.1, 0.1, 0.2]\n")
    write(tmp_path / "model.py", "_base_ = ['geometry.py']\nmodel = dict(voxel=voxel)\n")
    write(tmp_path / "data.py", "_base_ = ['geometry.py']\ndata = dict(voxel=voxel)\n")
    cfg = Config.fromfile(write(tmp_path / "exp.py", "_base_ = ['model.py', 'data.py']\n"))
    assert cfg.model.voxel == cfg.data.voxel == [0.1, 0.1, 0.2]


def test_cyclic_base(tmp_path):
    write(tmp_path / "a.py", "_base_ = 'b.py'\nx = 1\n")
    write(tmp_path / "b.py", "_base_ = ['a.py']\ny = 1\n")
    with pytest.raises(ConfigError, match=r"cyclic _base_.*a\.py -> .*b\.py -> .*a\.py"):
        Config.fromfile(tmp_path / "a.py")


def test_self_base_is_a_cycle(tmp_path):
    write(tmp_path / "a.py", "_base_ = 'a.py'\n")
    with pytest.raises(ConfigError, match="cyclic _base_"):
        Config.fromfile(tmp_path / "a.py")


def test_base_must_be_a_literal(tmp_path):
    path = write(tmp_path / "a.py", "name = 'b.py'\n_base_ = [name]\n")
    with pytest.raises(ConfigError, match=r"a\.py, line 2: _base_ must be a literal"):
        Config.fromfile(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"nothere\.py does not exist"):
        Config.fromfile(tmp_path / "nothere.py")


def test_missing_base_names_the_child(tmp_path):
    path = write(tmp_path / "child.py", "_base_ = 'gone.py'\n")
    with pytest.raises(ConfigError, match=r"gone\.py does not exist \(a _base_ of .*child\.py\)"):
        Config.fromfile(path)


def test_not_a_python_file(tmp_path):
    path = write(tmp_path / "cfg.yaml", "a: 1\n")
    with pytest.raises(ConfigError, match=r"cfg\.yaml is not a Python file"):
        Config.fromfile(path)


def test_syntax_error_names_file_line_and_text(tmp_path):
    path = write(tmp_path / "broken.py", "a = 1\nb = 2\nc = dict(x=1,, y=2)\n")
    with pytest.raises(ConfigError, match=r"broken\.py, line 3") as info:
        Config.fromfile(path)
    assert "c = dict(x=1,, y=2)" in str(info.value)
    assert isinstance(info.value.__cause__, SyntaxError)


def test_runtime_error_names_file_and_line(tmp_path):
    path = write(tmp_path / "boom.py", "a = 1\nb = a / 0\n")
    with pytest.raises(ConfigError, match=r"boom\.py, line 2: ZeroDivisionError") as info:
        Config.fromfile(path)
    assert "b = a / 0" in str(info.value)
    assert isinstance(info.value.__cause__, ZeroDivisionError)


def test_undefined_name_in_config(tmp_path):
    path = write(tmp_path / "cfg.py", "model = dict(\n    voxel=voxel_size,\n)\n")
    with pytest.raises(ConfigError, match=r"cfg\.py, line 2: NameError.*voxel_size") as info:
        Config.fromfile(path)
    assert isinstance(info.value.__cause__, NameError)


# ----------------------------------------------------------------- overrides
def override_cfg():
    return Config(
        dict(
            model=dict(
                backbone=dict(depth=18, scale=1.0, name="r18", pretrained=True, out_indices=(1, 2)),
                heads=[dict(loss=dict(weight=1.0)), dict(loss=dict(weight=0.5))],
                anchors=[1, 2],
                init=None,
            ),
            train_cfg=dict(max_epochs=10),
        )
    )


def test_merge_same_type_and_int_into_float():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.backbone.depth": 50, "model.backbone.scale": 2, "train_cfg.max_epochs": 3})
    assert cfg.model.backbone.depth == 50
    assert cfg.model.backbone.scale == 2.0 and type(cfg.model.backbone.scale) is float
    assert cfg.train_cfg.max_epochs == 3


def test_merge_list_and_tuple_convert_to_the_slot_type():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.backbone.out_indices": [0, 3], "model.anchors": (4, 5, 6)})
    assert cfg.model.backbone.out_indices == (0, 3)
    assert cfg.model.anchors == [4, 5, 6]


def test_merge_none_slot_and_none_value():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.init": dict(type="Pretrained"), "model.backbone.name": None})
    assert cfg.model.init == {"type": "Pretrained"} and cfg.model.init._cfg_path == "model.init"
    assert cfg.model.backbone.name is None


def test_merge_bool_is_not_int():
    cfg = override_cfg()
    with pytest.raises(ConfigError, match=r"model\.backbone\.depth.*int 18.*bool True"):
        cfg.merge_from_dict({"model.backbone.depth": True})
    with pytest.raises(ConfigError, match=r"model\.backbone\.pretrained.*bool True.*int 0"):
        cfg.merge_from_dict({"model.backbone.pretrained": 0})
    cfg.merge_from_dict({"model.backbone.pretrained": False})
    assert cfg.model.backbone.pretrained is False


def test_merge_mismatched_type():
    cfg = override_cfg()
    with pytest.raises(ConfigError, match=r"model\.backbone\.depth.*int 18.*float 2\.5"):
        cfg.merge_from_dict({"model.backbone.depth": 2.5})
    with pytest.raises(ConfigError, match=r"'model\.anchors'.*list.*str"):
        cfg.merge_from_dict({"model.anchors": "1,2"})


def test_merge_is_all_or_nothing():
    cfg = override_cfg()
    with pytest.raises(ConfigError):
        cfg.merge_from_dict({"model.backbone.depth": 50, "model.backbone.dpeth": 1})
    assert cfg.model.backbone.depth == 18


def test_merge_unknown_key_with_did_you_mean():
    cfg = override_cfg()
    with pytest.raises(ConfigError, match=r"'model\.backbone\.dpeth'.*no key 'dpeth'.*Did you mean 'depth'.*'scale'"):
        cfg.merge_from_dict({"model.backbone.dpeth": 50})
    with pytest.raises(ConfigError, match=r"'model\.neck\.x'.*model has no key 'neck'"):
        cfg.merge_from_dict({"model.neck.x": 1})
    with pytest.raises(ConfigError, match=r"the top level has no key 'trian_cfg'.*Did you mean 'train_cfg'"):
        cfg.merge_from_dict({"trian_cfg.max_epochs": 1})


def test_merge_allow_new_keys():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.backbone.frozen": 1, "model.neck.type": "FPN", "seed": 3}, allow_new_keys=True)
    assert cfg.model.backbone.frozen == 1
    assert cfg.model.neck == {"type": "FPN"} and cfg.model.neck._cfg_path == "model.neck"
    assert cfg.seed == 3


def test_merge_dict_value_merges_recursively():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.backbone": dict(depth=101)})
    assert cfg.model.backbone.to_dict() == {
        "depth": 101, "scale": 1.0, "name": "r18", "pretrained": True, "out_indices": (1, 2)
    }
    with pytest.raises(ConfigError, match=r"'model\.backbone\.scale'.*float 1\.0.*str"):
        cfg.merge_from_dict({"model": dict(backbone=dict(scale="big"))})
    cfg.merge_from_dict({"model.backbone": dict(_delete_=True, type="Swin")})
    assert cfg.model.backbone.to_dict() == {"type": "Swin"}


def test_merge_list_index_both_syntaxes():
    cfg = override_cfg()
    cfg.merge_from_dict({"model.heads.0.loss.weight": 2.0, "model.heads[1].loss.weight": 3})
    assert cfg.model.heads[0].loss.weight == 2.0
    assert cfg.model.heads[1].loss.weight == 3.0
    assert cfg.model.heads[1].loss._cfg_path == "model.heads[1].loss"
    cfg.merge_from_dict({"model.backbone.out_indices[1]": 7})
    assert cfg.model.backbone.out_indices == (1, 7)


def test_merge_index_errors():
    cfg = override_cfg()
    with pytest.raises(ConfigError, match=r"index 2 is out of range for model\.heads, a list of 2 items"):
        cfg.merge_from_dict({"model.heads[2].loss.weight": 1.0})
    with pytest.raises(ConfigError, match=r"model\.heads is a list of 2 items; index it with a number"):
        cfg.merge_from_dict({"model.heads.first": 1.0})
    with pytest.raises(ConfigError, match="malformed config key"):
        cfg.merge_from_dict({"model..heads": 1})


def test_merge_type_key_takes_a_name_or_a_class():
    cfg = Config(dict(model=dict(type="ResNet")))
    cfg.merge_from_dict({"model.type": Fraction})
    assert cfg.model.type is Fraction
    cfg.merge_from_dict(parse_cfg_options(["model.type=Swin"]))
    assert cfg.model.type == "Swin"


def test_parse_cfg_options():
    options = parse_cfg_options(
        ["a.b=1", "c=[1, 2]", "d=None", "e=true", "E=FALSE", "f=hello", "g=(1,2)", "h=1e-4", "i=a,b", "j='q'",
         "k=x=y", "n=none"]
    )
    parsed = {k: v.parsed for k, v in options.items()}
    assert parsed == {
        "a.b": 1, "c": [1, 2], "d": None, "e": True, "E": False, "f": "hello", "g": (1, 2), "h": 1e-4,
        "i": "a,b", "j": "q", "k": "x=y", "n": None,
    }
    assert options["a.b"] == CliValue("1", 1)
    assert options["e"].raw == "true"


def test_parse_cfg_options_rejects_pairs_without_equals():
    with pytest.raises(ConfigError, match="key=value.*'max_epochs'"):
        parse_cfg_options(["a=1", "max_epochs"])


def test_cli_values_use_raw_text_for_str_slots():
    cfg = Config(dict(name="run", tag="x", mode="auto", epochs=10, lr=0.1, flag=False, size=[1, 1], opt=None))
    cfg.merge_from_dict(parse_cfg_options(
        ["name=123", "tag=true", "mode=[a]", "epochs=20", "lr=1", "flag=True", "size=(3,4)", "opt=adam"]
    ))
    assert cfg.to_dict() == dict(
        name="123", tag="true", mode="[a]", epochs=20, lr=1.0, flag=True, size=[3, 4], opt="adam"
    )
    cfg.merge_from_dict(parse_cfg_options(["name=None"]))
    assert cfg.name is None
    with pytest.raises(ConfigError, match=r"'epochs'.*int 20.*str 'ten'"):
        cfg.merge_from_dict(parse_cfg_options(["epochs=ten"]))


def test_plain_values_from_code_are_taken_as_they_are():
    cfg = Config(dict(name="run"))
    with pytest.raises(ConfigError, match=r"'name'.*str 'run'.*int 123"):
        cfg.merge_from_dict({"name": 123})


# ------------------------------------------------------------------- dumping
def test_dump_round_trip(tmp_path):
    write(tmp_path / "base.py", "custom_imports = dict(imports=['json'], allow_failed_imports=False)\n")
    path = write(
        tmp_path / "cfg.py",
        """
        _base_ = 'base.py'
        from fractions import Fraction
        from queue import Queue
        from asyncio import Queue as AsyncQueue
        import os.path
        join = 5
        model = dict(
            type=Fraction,
            queues=[Queue, AsyncQueue],
            fn=os.path.join,
            img_backbone=dict(type='ResNet', depth=50, out_indices=(0, 1, 2, 3), frozen=None),
            render_heads=[dict(type='Rgb', loss=dict(weight=1.0)), dict(type='Depth', far=float('inf'))],
            single=(5,),
            empty=((), [], dict()),
            odd_keys={'a-b': 1, 3: 'three', 'class': True, (1, 2): -0.5},
        )
        floats = [float('inf'), float('-inf'), -1.5, 1e-12, -3, 0]
        text = 'it\\'s "quoted"\\nsecond line'
        flags = [True, False, None]
        long_list = list(range(40))
        """,
    )
    cfg = Config.fromfile(path)
    out = tmp_path / "work" / "dumped.py"
    cfg.dump(out)
    dumped = out.read_text()
    assert "float('inf')" in dumped and "float('-inf')" in dumped
    assert "from fractions import Fraction" in dumped
    assert "_base_" not in dumped
    assert "custom_imports = dict(imports=['json'], allow_failed_imports=False)" in dumped
    assert "\njoin = 5\n" in dumped and "join_2" in dumped  # os.path.join imported under another name
    assert os.listdir(out.parent) == ["dumped.py"]  # no temporary file left behind

    loaded = Config.fromfile(out)
    assert loaded.to_dict() == cfg.to_dict()
    assert loaded.model.type is Fraction
    assert loaded.model.queues[0] is queue.Queue and loaded.model.queues[1] is not queue.Queue
    assert loaded.model.fn is os.path.join
    assert loaded.model.single == (5,)
    assert "long_list = [\n    0, 1, 2," in dumped  # scalars packed, not one per line
    assert loaded.filename == str(out)
    assert loaded.pretty_text.splitlines()[1:] == cfg.pretty_text.splitlines()[1:]  # header names the file


def test_dump_nan(tmp_path):
    cfg = Config(dict(x=float("nan")))
    cfg.dump(tmp_path / "nan.py")
    assert math.isnan(Config.fromfile(tmp_path / "nan.py").x)


def test_dump_rejects_what_cannot_be_written(tmp_path):
    class Local:
        pass

    with pytest.raises(ConfigError, match=r"'model\.type'.*cannot be written as an import"):
        Config(dict(model=dict(type=Local))).dump(tmp_path / "a.py")
    with pytest.raises(ConfigError, match=r"'model\.fn'"):
        Config(dict(model=dict(fn=lambda x: x))).dump(tmp_path / "a.py")
    with pytest.raises(ConfigError, match=r"'data\.root'.*has no source form"):
        Config(dict(data=dict(root=object()))).dump(tmp_path / "a.py")
    with pytest.raises(ConfigError, match="must end in .py"):
        Config(dict(a=1)).dump(tmp_path / "a.json")
    with pytest.raises(ConfigError, match="'_private'"):
        Config({"_private": 1}).dump(tmp_path / "a.py")
    with pytest.raises(ConfigError, match="'runner'.*top level"):
        Config(dict(runner=Fraction)).dump(tmp_path / "a.py")
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------ custom_imports
def encoder_module(name):
    return f"""
from nsmae.registry import MODELS


@MODELS.register_module(name={name!r})
class MyEncoder:
    def __init__(self, channels=8):
        self.channels = channels
"""


@pytest.mark.parametrize("module_place", ["beside_config", "working_dir"])
def test_custom_imports(tmp_path, monkeypatch, isolated_imports, module_place):
    name = f"MyEncoder_{uuid.uuid4().hex}"
    config_dir, work_dir = tmp_path / "configs", tmp_path / "work"
    work_dir.mkdir()
    write((config_dir if module_place == "beside_config" else work_dir) / "my_encoders.py", encoder_module(name))
    path = write(
        config_dir / "cfg.py",
        f"""
        custom_imports = dict(imports=['my_encoders'], allow_failed_imports=False)
        img_backbone = dict(type={name!r}, channels=32)
        """,
    )
    monkeypatch.chdir(work_dir)
    cfg = Config.fromfile(path)
    encoder = MODELS.build(cfg.img_backbone)
    assert type(encoder).__name__ == "MyEncoder" and type(encoder).__module__ == "my_encoders"
    assert encoder.channels == 32


def test_failed_custom_import(tmp_path, isolated_imports):
    path = write(tmp_path / "cfg.py", "custom_imports = dict(imports=['no_such_module_xyz'])\n")
    with pytest.raises(ConfigError,
                       match=r"cfg\.py: custom_imports cannot import 'no_such_module_xyz'.*sys\.path") as info:
        Config.fromfile(path)
    assert isinstance(info.value.__cause__, ImportError)
    assert Config.fromfile(path, import_custom_modules=False).custom_imports.imports == ["no_such_module_xyz"]


def test_allowed_failed_custom_import_warns(tmp_path, isolated_imports):
    path = write(
        tmp_path / "cfg.py", "custom_imports = dict(imports='no_such_module_xyz', allow_failed_imports=True)\nx = 1\n"
    )
    with pytest.warns(UserWarning, match="no_such_module_xyz"):
        cfg = Config.fromfile(path)
    assert cfg.x == 1


@pytest.mark.parametrize(
    "spec",
    ["['a']", "dict(modules=['a'])", "dict(imports=[1])", "dict(imports=['a'], allow_failed_imports='no')"],
)
def test_malformed_custom_imports(tmp_path, isolated_imports, spec):
    path = write(tmp_path / "cfg.py", f"custom_imports = {spec}\n")
    with pytest.raises(ConfigError, match="custom_imports"):
        Config.fromfile(path)


# ----------------------------------------------------- together with registry
def test_unknown_type_names_the_config_path(tmp_path):
    path = write(tmp_path / "cfg.py", "model = dict(type='Det', img_backbone=dict(type='NoSuchEncoder'))\n")
    cfg = Config.fromfile(path)
    with pytest.raises(RegistryError, match=r"'NoSuchEncoder'.*config path: model\.img_backbone"):
        MODELS.build(cfg.model.img_backbone)


def test_nested_build_names_the_config_path(tmp_path, isolated_imports):
    name = f"Det_{uuid.uuid4().hex}"

    @MODELS.register_module(name=name)
    class Det:
        def __init__(self, render_heads):
            self.heads = [MODELS.build(h) for h in render_heads]

    path = write(tmp_path / "cfg.py", f"model = dict(type={name!r}, render_heads=[dict(type='NoSuchHead')])\n")
    with pytest.raises(RegistryError, match=r"config path: model\.render_heads\[0\]"):
        MODELS.build(Config.fromfile(path).model)
    path = write(tmp_path / "cfg2.py", f"model = dict(type={name!r}, render_heads=[dict(type={name!r}, x=1)])\n")
    with pytest.raises(BuildError, match=r"at config path model\.render_heads\[0\] got unexpected argument 'x'"):
        MODELS.build(Config.fromfile(path).model)
