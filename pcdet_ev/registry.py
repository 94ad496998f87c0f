"""Name -> class registries, one per module kind (OpenPCDet's `__all__` dicts, made safe).

A config names a module by `NAME` (`MODEL.VFE.NAME: MeanVFE`); the detector builder looks it up
in the registry of that kind and calls it with the keyword arguments the kind's call contract
lists (OpenPCDet's builder contracts, printed in each registry's docstring: `help(VFE)`).

Add a module from your own code without editing the package:

    from pcdet_ev.registry import VFE

    @VFE.register                 # or @VFE.register(), @VFE.register(name="MyAlias")
    class MyVFE(torch.nn.Module):
        def __init__(self, model_cfg, num_point_features, **kwargs): ...

and name the module that defines it in the config's top-level `CUSTOM_IMPORTS: [my_pkg.my_vfe]`
(tools call `pcdet_ev.config.import_custom_modules(cfg)` before building the model).

Duplicate names raise; an unknown name lists the known ones. Before a lookup fails, the package's
implementation packages (`IMPLEMENTATION_PACKAGES`) are imported once, so a module cannot be
missing only because nobody imported its file. Datasets are looked up by `DATA_CONFIG.DATASET`:
`DATASET.get(cfg.DATA_CONFIG.DATASET)`, or `DATASET.build(cfg.DATA_CONFIG, class_names=...)`.

This module must stay cheap to import: no torch.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any, Dict, Iterator, List, Optional, Sequence, Set

from .config.errors import ConfigError

__all__ = [
    "BACKBONE_2D",
    "BACKBONE_3D",
    "DATASET",
    "DENSE_HEAD",
    "DETECTOR",
    "EVENT_BACKBONE",
    "IMAGE_BACKBONE",
    "IMPLEMENTATION_PACKAGES",
    "MAP_TO_BEV",
    "REGISTRIES",
    "ROI_HEAD",
    "VFE",
    "Registry",
    "UnknownModuleError",
    "accepted_kwargs",
    "import_implementations",
]

# Packages whose import registers every shipped implementation (their __init__ imports all
# modules). Read at call time by registries built without their own list.
IMPLEMENTATION_PACKAGES: Sequence[str] = ("pcdet_ev.models", "pcdet_ev.datasets")

_imported_packages: Set[str] = set()


class UnknownModuleError(ConfigError, KeyError):
    """A NAME that no registered module has; a ConfigError so tools print it as one line."""


def import_implementations(packages: Optional[Sequence[str]] = None) -> None:
    """Imports each package once (default `IMPLEMENTATION_PACKAGES`); a package that does not
    exist (yet) is skipped, any other import error propagates."""
    for package in IMPLEMENTATION_PACKAGES if packages is None else packages:
        if package in _imported_packages:
            continue
        # Marked before importing: a lookup made while the package itself is being imported
        # must not start the import again.
        _imported_packages.add(package)
        try:
            importlib.import_module(package)
        except ModuleNotFoundError as exc:
            if exc.name != package:  # the package exists but something it imports is missing
                _imported_packages.discard(package)
                raise
        except BaseException:
            _imported_packages.discard(package)
            raise


def accepted_kwargs(cls: Any, candidates: Mapping[str, Any]) -> Dict[str, Any]:
    """The entries of `candidates` that `cls`'s constructor names (all of them when it takes
    `**kwargs`): builders offer every module of a kind the same arguments (OpenPCDet's builder
    contract), while keyword-only constructors take only what they use, so a misspelled
    argument cannot be swallowed."""
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin): offer everything
        return dict(candidates)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(candidates)
    return {k: v for k, v in candidates.items() if k in params}


def _describe(obj: Any) -> str:
    module = getattr(obj, "__module__", None)
    qualname = getattr(obj, "__qualname__", None) or repr(obj)
    return f"{module}.{qualname}" if module else qualname


class Registry:
    """Maps NAME -> class for one module kind; the instance docstring states the call contract.

    `kind` is the config section the names come from (`VFE` for `MODEL.VFE.NAME`),
    `call_contract` what `build` (or a builder) calls a registered class with. `name_key` and
    `cfg_kwarg` say which config key holds the name and which keyword receives the config
    section (`NAME` / `model_cfg`, OpenPCDet's builder contract; `DATASET` / `dataset_cfg` for
    datasets). `implementation_packages` defaults to the module's `IMPLEMENTATION_PACKAGES`.
    """

    def __init__(
        self,
        kind: str,
        call_contract: str,
        *,
        name_key: str = "NAME",
        cfg_kwarg: str = "model_cfg",
        implementation_packages: Optional[Sequence[str]] = None,
    ) -> None:
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"Registry kind must be a non-empty string, got {kind!r}")
        self._kind = kind
        self._call_contract = " ".join(call_contract.split())
        self._name_key = name_key
        self._cfg_kwarg = cfg_kwarg
        self._packages = None if implementation_packages is None else tuple(implementation_packages)
        self._obj_map: Dict[str, Any] = {}
        self.__doc__ = (
            f"Registry of {kind} modules.\n\nCall contract of registered classes: "
            f"{self._call_contract}"
        )

    @property
    def kind(self) -> str:
        return self._kind

    @property
    def call_contract(self) -> str:
        return self._call_contract

    # ------------------------------------------------------------------ registration

    def register(self, obj: Any = None, *, name: Optional[str] = None) -> Any:
        """Registers `obj` under `name` (default `obj.__name__`) and returns it unchanged.

        Forms: `@R.register`, `@R.register()`, `@R.register(name="Alias")`, `R.register(cls)`.
        """
        if isinstance(obj, str) and name is None:  # @R.register("Alias") reads naturally too
            obj, name = None, obj
        if obj is None:

            def decorator(target: Any) -> Any:
                return self._add(target, name)

            return decorator
        return self._add(obj, name)

    def _add(self, obj: Any, name: Optional[str]) -> Any:
        if not callable(obj):
            raise TypeError(f"{self._kind}.register expects a class or callable, got {obj!r}")
        key = obj.__name__ if name is None else name
        if not isinstance(key, str) or not key:
            raise ValueError(f"{self._kind} NAME must be a non-empty string, got {key!r}")
        existing = self._obj_map.get(key)
        if existing is not None and existing is not obj:
            # importlib.reload makes a new class with the same module and qualname: replace it.
            same_definition = getattr(existing, "__module__", None) == getattr(
                obj, "__module__", None
            ) and getattr(existing, "__qualname__", None) == getattr(obj, "__qualname__", None)
            if not same_definition:
                raise ValueError(
                    f"{self._kind} NAME '{key}' is already registered to {_describe(existing)}; "
                    f"cannot register {_describe(obj)} under the same name "
                    f"(pass name=... to register it under another one)"
                )
        self._obj_map[key] = obj
        return obj

    def unregister(self, name: str) -> Any:
        """Removes `name` and returns what was registered under it (tests clean up with it)."""
        if name not in self._obj_map:
            raise UnknownModuleError(self._unknown_message(name))
        return self._obj_map.pop(name)

    # ------------------------------------------------------------------ lookup

    def _ensure_implementations(self) -> None:
        import_implementations(self._packages)

    def _unknown_message(self, name: Any) -> str:
        label = self._kind if self._name_key == self._kind else f"{self._kind} {self._name_key}"
        known = f"known: {', '.join(sorted(self._obj_map))}" if self._obj_map else "none registered"
        return f"unknown {label} {name!r} ({known})"

    def get(self, name: str) -> Any:
        """The class registered as `name`; UnknownModuleError (listing the known names) if none.

        Works with any name string, e.g. `DATASET.get(cfg.DATA_CONFIG.DATASET)`.
        """
        if isinstance(name, str) and name in self._obj_map:
            return self._obj_map[name]
        self._ensure_implementations()
        if isinstance(name, str) and name in self._obj_map:
            return self._obj_map[name]
        raise UnknownModuleError(self._unknown_message(name))

    def build(self, cfg: Mapping, *, key_path: str = "", **kwargs: Any) -> Any:
        """`get(cfg.NAME)(model_cfg=cfg, **kwargs)`, OpenPCDet's builder call; `key_path` (such
        as `MODEL.VFE`) names the section in error messages."""
        where = key_path or "config"
        if not isinstance(cfg, Mapping):
            raise ConfigError(
                f"{where}: expected a section with {self._name_key} (a {self._kind}), "
                f"got {type(cfg).__name__}"
            )
        if self._name_key not in cfg:
            self._ensure_implementations()
            known = ", ".join(sorted(self._obj_map)) or "none registered"
            raise ConfigError(
                f"{where}: missing {self._name_key} (which {self._kind} to build; known: {known})"
            )
        try:
            cls = self.get(cfg[self._name_key])
        except UnknownModuleError as exc:
            raise UnknownModuleError(f"{where}.{self._name_key}: {exc}") from None
        return cls(**{self._cfg_kwarg: cfg}, **accepted_kwargs(cls, kwargs))

    def names(self) -> List[str]:
        """Every registered name, sorted (implementation packages imported first)."""
        self._ensure_implementations()
        return sorted(self._obj_map)

    def items(self) -> List[tuple]:
        """`(name, class)` pairs sorted by name."""
        self._ensure_implementations()
        return sorted(self._obj_map.items())

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        if name in self._obj_map:
            return True
        self._ensure_implementations()
        return name in self._obj_map

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        self._ensure_implementations()
        return len(self._obj_map)

    def __repr__(self) -> str:
        # No imports here: repr must be free of side effects.
        return f"Registry({self._kind}: {', '.join(sorted(self._obj_map)) or 'empty'})"


_GRID = (
    "point_cloud_range=(6,) float [x_min, y_min, z_min, x_max, y_max, z_max] m, "
    "voxel_size=(3,) float m, grid_size=(3,) int in x, y, z order"
)

VFE = Registry(
    "VFE",
    f"cls(model_cfg=MODEL.VFE, num_point_features=int, {_GRID}, "
    "depth_downsample_factor=int or None); provides get_output_feature_dim() -> int; "
    "forward(batch_dict) adds voxel_features (M, C).",
)
BACKBONE_3D = Registry(
    "BACKBONE_3D",
    "cls(model_cfg=MODEL.BACKBONE_3D, input_channels=int, grid_size=(3,) int xyz, "
    "voxel_size=(3,) float, point_cloud_range=(6,) float); provides num_point_features (int) "
    "and backbone_channels (dict x_conv1..4 -> int); forward adds encoded_spconv_tensor and "
    "multi_scale_3d_features / multi_scale_3d_strides.",
)
MAP_TO_BEV = Registry(
    "MAP_TO_BEV",
    "cls(model_cfg=MODEL.MAP_TO_BEV, grid_size=(3,) int xyz); provides num_bev_features (int); "
    "forward adds spatial_features (B, C, H, W).",
)
BACKBONE_2D = Registry(
    "BACKBONE_2D",
    "cls(model_cfg=MODEL.BACKBONE_2D, input_channels=int); provides num_bev_features (int); "
    "forward adds spatial_features_2d (B, C, H, W).",
)
DENSE_HEAD = Registry(
    "DENSE_HEAD",
    "cls(model_cfg=MODEL.DENSE_HEAD, input_channels=int, num_class=int (1 if "
    "CLASS_AGNOSTIC), class_names=list[str], grid_size=(3,) int xyz, point_cloud_range=(6,) "
    "float, predict_boxes_when_training=bool (True when there is a ROI_HEAD), voxel_size=(3,) "
    "float); provides get_loss() -> (loss, tb_dict); forward adds rois / roi_scores / "
    "roi_labels or final_box_dicts.",
)
ROI_HEAD = Registry(
    "ROI_HEAD",
    "cls(model_cfg=MODEL.ROI_HEAD, input_channels=int, backbone_channels=dict name -> int, "
    "point_cloud_range=(6,) float, voxel_size=(3,) float, num_class=int); provides "
    "get_loss(tb_dict) -> (loss, tb_dict); forward adds batch_cls_preds / batch_box_preds.",
)
IMAGE_BACKBONE = Registry(
    "IMAGE_BACKBONE",
    "cls(model_cfg=MODEL.IMAGE_BACKBONE, input_channels=int (3 for RGB)); forward(batch_dict) "
    "reads images (B, 3, H, W) and adds the stride-4 image features the RoI head samples.",
)
EVENT_BACKBONE = Registry(
    "EVENT_BACKBONE",
    "cls(model_cfg=MODEL.EVENT_BACKBONE, input_channels=int (event voxel bins, 5)); "
    "forward(event_voxels (N, bins, H, W) float) -> (N, C, ceil(H / 4), ceil(W / 4)) (N: the "
    "blind-time windows of a batch, flattened); attributes num_event_features (C) and "
    "feature_stride (4).",
)
DETECTOR = Registry(
    "DETECTOR",
    "cls(model_cfg=MODEL, num_class=int, dataset=DatasetTemplate), looked up by MODEL.NAME; "
    "forward(batch_dict) returns (ret_dict, tb_dict, disp_dict) in training, "
    "(pred_dicts, recall_dict) in eval.",
)
DATASET = Registry(
    "DATASET",
    "cls(dataset_cfg=DATA_CONFIG, class_names=list[str], training=bool, root_path=Path or "
    "None, logger=logging.Logger or None), looked up by DATA_CONFIG.DATASET; a "
    "DatasetTemplate subclass.",
    name_key="DATASET",
    cfg_kwarg="dataset_cfg",
)

# Config section name -> registry. MODEL.<section>.NAME for the model modules; DETECTOR is
# named by MODEL.NAME and DATASET by DATA_CONFIG.DATASET.
REGISTRIES: Dict[str, Registry] = {
    r.kind: r
    for r in (
        VFE,
        BACKBONE_3D,
        MAP_TO_BEV,
        BACKBONE_2D,
        DENSE_HEAD,
        ROI_HEAD,
        IMAGE_BACKBONE,
        EVENT_BACKBONE,
        DETECTOR,
        DATASET,
    )
}
