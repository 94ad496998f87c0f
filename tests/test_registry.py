"""pcdet_ev.registry: registration forms, lookups, builds, user modules, the shipped registries."""

from __future__ import annotations

import importlib
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from easydict import EasyDict

import pcdet_ev.registry as registry_mod
from pcdet_ev.config import ConfigError, cfg_from_yaml_file, import_custom_modules
from pcdet_ev.registry import DATASET, REGISTRIES, VFE, Registry, UnknownModuleError

EXPECTED_KINDS = [
    "VFE",
    "BACKBONE_3D",
    "MAP_TO_BEV",
    "BACKBONE_2D",
    "DENSE_HEAD",
    "ROI_HEAD",
    "IMAGE_BACKBONE",
    "EVENT_BACKBONE",
    "DETECTOR",
    "DATASET",
]


def local_registry(kind: str = "VFE") -> Registry:
    """A registry that imports no implementation packages, so lookups stay local to the test."""
    return Registry(kind, "cls(model_cfg=..., x=int)", implementation_packages=())


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    importlib.invalidate_caches()
    return path


@pytest.fixture
def clean_registries():
    """Removes whatever the test registered from outside the package into the shared
    registries; entries the package's own imports added meanwhile stay (later tests need them)."""
    before = {kind: dict(reg._obj_map) for kind, reg in REGISTRIES.items()}
    yield
    for kind, reg in REGISTRIES.items():
        for name, obj in list(reg._obj_map.items()):
            if name in before[kind] and before[kind][name] is obj:
                continue
            if not getattr(obj, "__module__", "").startswith("pcdet_ev."):
                reg.unregister(name)


@pytest.fixture
def user_modules(tmp_path, monkeypatch):
    """Puts tmp_path/user_mods on sys.path; the modules written there leave sys.modules after."""
    folder = tmp_path / "user_mods"
    folder.mkdir()
    monkeypatch.syspath_prepend(str(folder))
    before = set(sys.modules)
    yield folder
    for name in set(sys.modules) - before:
        module_file = getattr(sys.modules[name], "__file__", None) or ""
        if module_file.startswith(str(folder)):
            del sys.modules[name]


# --------------------------------------------------------------------------- registration


def test_register_forms_return_the_class_unchanged():
    reg = local_registry()

    @reg.register
    class Plain:
        pass

    @reg.register()
    class Called:
        pass

    @reg.register(name="Alias")
    class Named:
        pass

    @reg.register("PositionalAlias")
    class Positional:
        pass

    class Direct:
        pass

    assert reg.register(Direct) is Direct
    assert reg.register(Direct, name="DirectAlias") is Direct
    assert isinstance(Plain, type) and Plain.__name__ == "Plain"
    assert reg.names() == [
        "Alias",
        "Called",
        "Direct",
        "DirectAlias",
        "Plain",
        "PositionalAlias",
    ]
    assert reg.get("Alias") is Named and "Named" not in reg
    assert reg.get("PositionalAlias") is Positional
    assert reg.get("Plain") is Plain and reg.get("Called") is Called


def test_duplicate_name_raises_naming_both_classes():
    reg = local_registry()

    @reg.register(name="MeanVFE")
    class First:
        pass

    class Second:
        pass

    with pytest.raises(ValueError) as info:
        reg.register(Second, name="MeanVFE")
    msg = str(info.value)
    assert "'MeanVFE'" in msg
    assert f"{__name__}.{First.__qualname__}" in msg
    assert f"{__name__}.{Second.__qualname__}" in msg
    assert reg.get("MeanVFE") is First  # the first registration stays


def test_registering_the_same_object_again_is_a_noop():
    reg = local_registry()

    class Same:
        pass

    reg.register(Same)
    assert reg.register(Same) is Same
    assert len(reg) == 1 and reg.get("Same") is Same


def test_reloaded_module_replaces_its_own_class(user_modules, clean_registries):
    write(
        user_modules / "reload_me_mod.py",
        """
        from pcdet_ev.registry import VFE

        @VFE.register
        class ReloadedVFE:
            pass
        """,
    )
    module = importlib.import_module("reload_me_mod")
    first = VFE.get("ReloadedVFE")
    importlib.reload(module)  # a new class object with the same module and qualname
    assert VFE.get("ReloadedVFE") is module.ReloadedVFE is not first


def test_register_rejects_non_callables_and_bad_names():
    reg = local_registry()
    with pytest.raises(TypeError, match="expects a class or callable"):
        reg.register(42)
    with pytest.raises(ValueError, match="non-empty string"):
        reg.register(lambda: None, name="")


def test_unregister():
    reg = local_registry()

    class Gone:
        pass

    reg.register(Gone)
    assert reg.unregister("Gone") is Gone
    assert "Gone" not in reg and len(reg) == 0
    with pytest.raises(UnknownModuleError):
        reg.unregister("Gone")


# --------------------------------------------------------------------------- lookup


def test_unknown_name_lists_known_names():
    reg = local_registry("VFE")
    with pytest.raises(UnknownModuleError) as info:
        reg.get("Foo")
    assert str(info.value) == "unknown VFE NAME 'Foo' (none registered)"

    class MeanVFE:
        pass

    class PillarVFE:
        pass

    reg.register(PillarVFE)
    reg.register(MeanVFE)
    with pytest.raises(UnknownModuleError) as info:
        reg.get("Foo")
    err = info.value
    assert str(err) == "unknown VFE NAME 'Foo' (known: MeanVFE, PillarVFE)"
    assert isinstance(err, KeyError) and isinstance(err, ConfigError)
    assert isinstance(err, ValueError)
    again = pickle.loads(pickle.dumps(err))
    assert type(again) is UnknownModuleError and str(again) == str(err)
    with pytest.raises(UnknownModuleError, match=r"unknown VFE NAME 3 "):
        reg.get(3)


def test_dataset_registry_message_and_build():
    reg = Registry(
        "DATASET",
        "cls(dataset_cfg=DATA_CONFIG, ...)",
        name_key="DATASET",
        cfg_kwarg="dataset_cfg",
        implementation_packages=(),
    )

    class EvSynthDataset:
        def __init__(self, dataset_cfg, class_names, training):
            self.args = (dataset_cfg, class_names, training)

    reg.register(EvSynthDataset)
    data_cfg = EasyDict({"DATASET": "EvSynthDataset", "DATA_PATH": "x"})
    ds = reg.build(data_cfg, key_path="DATA_CONFIG", class_names=["Vehicle"], training=False)
    assert ds.args == (data_cfg, ["Vehicle"], False)
    assert reg.get(data_cfg.DATASET) is EvSynthDataset
    with pytest.raises(UnknownModuleError) as info:
        reg.build({"DATASET": "Kitti"}, key_path="DATA_CONFIG")
    assert str(info.value) == (
        "DATA_CONFIG.DATASET: unknown DATASET 'Kitti' (known: EvSynthDataset)"
    )
    # The shipped DATASET registry follows the same OpenPCDet contract.
    assert DATASET._name_key == "DATASET" and DATASET._cfg_kwarg == "dataset_cfg"


def test_containers_iteration_and_repr():
    reg = local_registry("MAP_TO_BEV")
    for name in ("B", "A", "C"):
        reg.register(type(name, (), {}))
    assert list(reg) == ["A", "B", "C"] == reg.names()
    assert [n for n, _ in reg.items()] == ["A", "B", "C"]
    assert len(reg) == 3 and "B" in reg and "D" not in reg
    assert repr(reg) == "Registry(MAP_TO_BEV: A, B, C)"
    assert repr(local_registry("X")) == "Registry(X: empty)"


def test_docstring_states_the_call_contract():
    reg = Registry("ROI_HEAD", "cls(model_cfg=MODEL.ROI_HEAD, input_channels=int)")
    assert "cls(model_cfg=MODEL.ROI_HEAD, input_channels=int)" in reg.__doc__
    assert reg.call_contract == "cls(model_cfg=MODEL.ROI_HEAD, input_channels=int)"
    assert reg.kind == "ROI_HEAD"


# --------------------------------------------------------------------------- implementation imports


@pytest.fixture
def fresh_implementations(monkeypatch, user_modules, tmp_path):
    """Points the shared registries at a fake implementation package written into tmp_path."""
    monkeypatch.setattr(registry_mod, "_imported_packages", set())

    def use(packages):
        monkeypatch.setattr(registry_mod, "IMPLEMENTATION_PACKAGES", tuple(packages))

    return use


def test_get_imports_the_implementation_packages_once(
    fresh_implementations, user_modules, tmp_path, clean_registries
):
    log = tmp_path / "imports.log"
    write(
        user_modules / "fake_impl_pkg" / "__init__.py",
        f"""
        from pathlib import Path
        from pcdet_ev.registry import VFE
        with open({str(log)!r}, "a") as f:
            f.write("imported\\n")

        @VFE.register
        class LateRegisteredVFE:
            def __init__(self, model_cfg, **kwargs):
                self.model_cfg = model_cfg
        """,
    )
    fresh_implementations(["fake_impl_pkg", "pcdet_ev_missing_impl_pkg"])
    assert not log.exists()
    assert VFE.get("LateRegisteredVFE").__name__ == "LateRegisteredVFE"
    assert log.read_text() == "imported\n"
    sys.modules.pop("fake_impl_pkg")
    with pytest.raises(UnknownModuleError, match="LateRegisteredVFE"):
        VFE.get("StillUnknown")
    assert "LateRegisteredVFE" in VFE and "LateRegisteredVFE" in VFE.names()
    assert log.read_text() == "imported\n"  # once per process, not once per lookup


def test_missing_dependency_inside_an_implementation_package_is_not_hidden(
    fresh_implementations, user_modules
):
    write(user_modules / "impl_needs_dep" / "__init__.py", "import pcdet_ev_absent_dependency\n")
    fresh_implementations(["impl_needs_dep"])
    reg = Registry("VFE", "contract")  # the module-level package list is used
    with pytest.raises(ModuleNotFoundError) as info:
        reg.get("Anything")
    assert info.value.name == "pcdet_ev_absent_dependency"
    write(user_modules / "impl_needs_dep" / "__init__.py", "")
    sys.modules.pop("impl_needs_dep", None)
    with pytest.raises(UnknownModuleError):  # a failed import is retried on the next lookup
        reg.get("Anything")


def test_other_import_errors_propagate(fresh_implementations, user_modules):
    write(user_modules / "impl_broken" / "__init__.py", "raise RuntimeError('broken impl')\n")
    fresh_implementations(["impl_broken"])
    with pytest.raises(RuntimeError, match="broken impl"):
        Registry("VFE", "contract").get("Anything")


def test_registry_module_does_not_import_torch():
    code = "import sys, pcdet_ev.registry; print('torch' in sys.modules)"
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert res.stdout.strip() == "False"


# --------------------------------------------------------------------------- build


def test_build_passes_model_cfg_and_kwargs():
    reg = local_registry()

    @reg.register
    class Recorder:
        def __init__(self, model_cfg, **kwargs):
            self.model_cfg, self.kwargs = model_cfg, kwargs

    section = EasyDict({"NAME": "Recorder", "NUM_FILTERS": [64]})
    obj = reg.build(section, key_path="MODEL.VFE", num_point_features=4, grid_size=[8, 8, 1])
    assert obj.model_cfg is section
    assert obj.kwargs == {"num_point_features": 4, "grid_size": [8, 8, 1]}


def test_build_errors_name_the_key_path():
    reg = local_registry()
    reg.register(type("MeanVFE", (), {}))
    with pytest.raises(ConfigError) as info:
        reg.build(EasyDict({"NUM": 1}), key_path="MODEL.VFE")
    assert str(info.value) == "MODEL.VFE: missing NAME (which VFE to build; known: MeanVFE)"
    with pytest.raises(UnknownModuleError) as info:
        reg.build({"NAME": "MeanVfe"}, key_path="MODEL.VFE")
    assert str(info.value) == "MODEL.VFE.NAME: unknown VFE NAME 'MeanVfe' (known: MeanVFE)"
    with pytest.raises(ConfigError, match=r"MODEL\.VFE: expected a section with NAME"):
        reg.build(None, key_path="MODEL.VFE")
    with pytest.raises(ConfigError, match=r"^config: missing NAME"):
        reg.build({})


# --------------------------------------------------------------------------- user modules


class UserTestVFE:
    """A module defined in user code (this test file), not in the package."""

    def __init__(self, model_cfg, num_point_features, **kwargs):
        self.model_cfg = model_cfg
        self.num_point_features = num_point_features
        self.kwargs = kwargs


def test_user_module_registered_from_own_code(tmp_path, clean_registries):
    VFE.register(UserTestVFE)
    cfg_file = write(
        tmp_path / "user_model.yaml",
        """
        MODEL:
          NAME: Whatever
          VFE: {NAME: UserTestVFE, USE_NORM: true}
        """,
    )
    cfg = cfg_from_yaml_file(cfg_file)
    vfe = VFE.build(cfg.MODEL.VFE, key_path="MODEL.VFE", num_point_features=5, voxel_size=[1])
    assert isinstance(vfe, UserTestVFE)
    assert vfe.model_cfg is cfg.MODEL.VFE and vfe.model_cfg.USE_NORM is True
    assert vfe.num_point_features == 5 and vfe.kwargs == {"voxel_size": [1]}


def test_user_module_from_custom_imports(tmp_path, user_modules, clean_registries):
    write(
        user_modules / "my_user_pkg" / "my_head.py",
        """
        from pcdet_ev.registry import DENSE_HEAD

        @DENSE_HEAD.register(name="TmpUserHead")
        class UserHead:
            def __init__(self, model_cfg, input_channels, **kwargs):
                self.model_cfg = model_cfg
                self.input_channels = input_channels
        """,
    )
    write(user_modules / "my_user_pkg" / "__init__.py", "")
    cfg = cfg_from_yaml_file(
        write(
            tmp_path / "c.yaml",
            """
            CUSTOM_IMPORTS: [my_user_pkg.my_head]
            MODEL:
              DENSE_HEAD: {NAME: TmpUserHead, CLASS_AGNOSTIC: false}
            """,
        )
    )
    dense_head = REGISTRIES["DENSE_HEAD"]
    assert "TmpUserHead" not in dense_head._obj_map
    import_custom_modules(cfg)
    head = dense_head.build(cfg.MODEL.DENSE_HEAD, key_path="MODEL.DENSE_HEAD", input_channels=64)
    assert type(head).__name__ == "UserHead" and type(head).__module__ == "my_user_pkg.my_head"
    assert head.input_channels == 64 and head.model_cfg.CLASS_AGNOSTIC is False


# --------------------------------------------------------------------------- shipped registries


def test_every_registry_exists_with_its_kind():
    assert list(REGISTRIES) == EXPECTED_KINDS
    for kind, reg in REGISTRIES.items():
        assert isinstance(reg, Registry)
        assert reg.kind == kind
        assert getattr(registry_mod, kind) is reg
        assert reg.call_contract and reg.call_contract in " ".join(reg.__doc__.split())
    contracts = {kind: reg.call_contract for kind, reg in REGISTRIES.items()}
    for kind in EXPECTED_KINDS[:-1]:
        assert "model_cfg=MODEL" in contracts[kind]
    assert "dataset_cfg=DATA_CONFIG" in contracts["DATASET"]
    # OpenPCDet's builder keywords, per kind.
    for word in ("num_point_features", "point_cloud_range", "voxel_size", "grid_size"):
        assert word in contracts["VFE"]
    assert "depth_downsample_factor" in contracts["VFE"]
    assert "input_channels" in contracts["BACKBONE_3D"]
    assert "grid_size" in contracts["MAP_TO_BEV"]
    for word in ("num_class", "class_names", "predict_boxes_when_training"):
        assert word in contracts["DENSE_HEAD"]
    assert "backbone_channels" in contracts["ROI_HEAD"]
    assert "dataset=" in contracts["DETECTOR"] and "num_class" in contracts["DETECTOR"]
