"""CLI: ``python -m pcdet_ev.datasets.synthetic --out DIR [--cfg CFG] [--sequences N] ...``.

Writes a synthetic dataset in the official Ev-Waymo layout (see ``writer`` and
docs/DATASETS.md), parallel over sequences (spawned processes), deterministic per seed. With
``--cfg CFG`` (e.g. cfgs/dataset_configs/ev_synth_dataset.yaml, or a model config based on it)
the settings come from the config's GENERATOR section (top level or DATA_CONFIG; keys in
pcdet_ev.datasets.dataset_config.GENERATOR_KEYS, checked strictly); every flag given overrides
its key, and a setting neither states has the default shown by ``--help``. A non-empty --out is
refused unless --overwrite; a bad argument prints one `error: ...` line and exits with code 2
(--debug: with the traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Dict, List, Optional

from ...config import load_config, values
from ...config.errors import ConfigError
from ...config.keys import read
from ...utils.cli import add_debug_argument, run_cli
from ..dataset_config import GENERATOR_KEYS, check_section
from .generate import generator_preset
from .writer import write_dataset


def _default(key: str) -> Any:
    return read(None, GENERATOR_KEYS, key)


# Built-in settings (used when neither a flag nor GENERATOR states one): the default dataset,
# GENERATOR_KEYS' defaults (HFOV_DEG and MAX_SUBSTEPS are GeneratorConfig's; a test checks).
DEFAULTS = {
    "version": _default("VERSION"),
    "label_frame": None,  # the version's (generator_preset)
    "sequences": _default("SEQUENCES"),
    "val": None,  # a quarter of the sequences
    "frames": _default("FRAMES"),
    "seed": _default("SEED"),
    "height": _default("IMAGE_SHAPE")[0],
    "width": _default("IMAGE_SHAPE")[1],
    "hfov_deg": _default("HFOV_DEG"),
    "max_substeps": _default("MAX_SUBSTEPS"),
    "oracle": _default("ORACLE"),
    "voxels": _default("VOXELS"),
}


def build_parser(prog: Optional[str] = None) -> argparse.ArgumentParser:
    """The generator's argument parser (shared with tools/create_data.py ev_synth). Setting
    flags default to None (not given): `resolve_settings` fills them from --cfg or DEFAULTS."""
    d = DEFAULTS
    p = argparse.ArgumentParser(prog=prog, description="Synthetic Ev-Waymo generator")
    p.add_argument("--out", required=True, help="output folder (the dataset root)")
    p.add_argument(
        "--cfg",
        default=None,
        help="config whose GENERATOR section gives the settings (flags override)",
    )
    p.add_argument(
        "--generator-version",
        dest="version",
        type=int,
        choices=(1, 2),
        default=None,
        help=f"world version: 1 the straight road, 2 the city (default {d['version']})",
    )
    p.add_argument(
        "--label-frame",
        choices=("active", "sensor_at_t"),
        default=None,
        help="frame of the blind-time labels (default: version 1 active, 2 sensor_at_t)",
    )
    p.add_argument(
        "--sequences",
        type=int,
        default=None,
        help=f"number of sequences, train + val (default {d['sequences']})",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help=f"active frames (10 Hz) per sequence (default {d['frames']})",
    )
    p.add_argument("--seed", type=int, default=None, help=f"(default {d['seed']})")
    p.add_argument("--workers", type=int, default=2, help="parallel processes")
    p.add_argument("--val", type=int, default=None, help="val sequences (default: a quarter)")
    p.add_argument(
        "--oracle",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also write sensors at blind times (default: no)",
    )
    p.add_argument(
        "--voxels",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also write voxel/{N+1:04d}_{j}.npz (default: no)",
    )
    p.add_argument(
        "--height", type=int, default=None, help=f"image height (px, default {d['height']})"
    )
    p.add_argument(
        "--width", type=int, default=None, help=f"image width (px, default {d['width']})"
    )
    p.add_argument(
        "--hfov-deg",
        type=float,
        default=None,
        help=f"camera horizontal field of view (default {d['hfov_deg']})",
    )
    p.add_argument(
        "--max-substeps",
        type=int,
        default=None,
        help=f"cap on the renders per 100 ms interval fed to ESIM (default {d['max_substeps']})",
    )
    p.add_argument(
        "--labels-only",
        action="store_true",
        help="version 2: write the infos and stats.json only (no sensor files; statistics)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a non-empty --out (once the new dataset is complete)",
    )
    add_debug_argument(p)
    return p


def generator_settings(cfg_file: str) -> Dict[str, Any]:
    """The settings (DEFAULTS' names) the GENERATOR section of `cfg_file` states; ConfigError
    (one line naming the file and key) for an unknown key, a bad value or no GENERATOR."""
    cfg = load_config(cfg_file)
    where = str(cfg_file)
    data_cfg = cfg.get("DATA_CONFIG")
    if isinstance(data_cfg, Mapping) and data_cfg.get("GENERATOR") is not None:
        gen, path = data_cfg["GENERATOR"], "DATA_CONFIG.GENERATOR"
    elif cfg.get("GENERATOR") is not None:
        gen, path = cfg["GENERATOR"], "GENERATOR"
    else:
        raise ConfigError(f"{where}: no GENERATOR section (at the top level or in DATA_CONFIG)")
    check_section(gen, GENERATOR_KEYS, path, "the generator", where)

    at = f"{where}: {path}."
    out: Dict[str, Any] = {}
    if "SEQUENCES" in gen:
        seq = gen["SEQUENCES"]
        if isinstance(seq, Mapping):
            split_keys = GENERATOR_KEYS["SEQUENCES"].keys
            parts = [read(seq, split_keys, "train"), read(seq, split_keys, "val")]
            if not all(values.is_int(v, numpy=False) and v >= 0 for v in parts) or sum(parts) < 1:
                expected = "{train: int >= 0, val: int >= 0}, at least 1 in all"
                raise values.fail(at + "SEQUENCES", expected, seq)
            out["sequences"], out["val"] = sum(parts), parts[1]
        elif values.is_int(seq, numpy=False) and seq >= 1:
            out["sequences"] = seq
        else:
            raise values.fail(at + "SEQUENCES", "an int >= 1 or {train: int, val: int}", seq)
    for key, name in (("FRAMES", "frames"), ("MAX_SUBSTEPS", "max_substeps")):
        if key in gen:
            out[name] = values.integer(gen[key], at + key, low=1, numpy=False)
    if "VERSION" in gen:
        version = values.integer(gen["VERSION"], at + "VERSION", low=1, numpy=False)
        if version not in (1, 2):
            raise values.fail(at + "VERSION", "1 or 2", version)
        out["version"] = version
    if "LABEL_FRAME" in gen:
        if gen["LABEL_FRAME"] not in ("active", "sensor_at_t"):
            raise values.fail(at + "LABEL_FRAME", "'active' or 'sensor_at_t'", gen["LABEL_FRAME"])
        out["label_frame"] = gen["LABEL_FRAME"]
    if "SEED" in gen:
        out["seed"] = values.integer(gen["SEED"], at + "SEED", numpy=False)
    if "IMAGE_SHAPE" in gen:
        out["height"], out["width"] = values.int_list(
            gen["IMAGE_SHAPE"],
            at + "IMAGE_SHAPE",
            length=2,
            low=8,
            numpy=False,
            lists_only=True,
            expected="[H, W] ints >= 8",
        )
    if "HFOV_DEG" in gen:
        # the range is GeneratorConfig's check
        expected = "a number in [10, 150]"
        out["hfov_deg"] = values.number(
            gen["HFOV_DEG"], at + "HFOV_DEG", numpy=False, expected=expected
        )
    for key, name in (("ORACLE", "oracle"), ("VOXELS", "voxels")):
        if key in gen:
            out[name] = values.flag(gen[key], at + key)
    return out


def resolve_settings(args: argparse.Namespace) -> Dict[str, Any]:
    """Flags given > the --cfg GENERATOR section > DEFAULTS. --sequences replaces SEQUENCES
    whole (val then a quarter unless --val is given); --val alone keeps SEQUENCES' total."""
    from_cfg = generator_settings(args.cfg) if args.cfg else {}
    if args.sequences is not None:
        from_cfg.pop("val", None)
    settings = {**DEFAULTS, **from_cfg}
    for name in DEFAULTS:
        value = getattr(args, name)
        if value is not None:
            settings[name] = value
    return settings


def main(argv: Optional[List[str]] = None, prog: Optional[str] = None) -> dict:
    """Parses argv, writes the dataset, prints a one-line JSON summary; returns the stats."""
    args = build_parser(prog).parse_args(argv)
    s = resolve_settings(args)
    preset = generator_preset(s["version"])
    if s["label_frame"] is not None:
        preset = replace(preset, label_frame=s["label_frame"])
    if args.labels_only:
        if s["version"] != 2:
            raise ValueError("--labels-only: needs --generator-version 2 (or GENERATOR.VERSION 2)")
        preset = replace(preset, labels_only=True)
    config = replace(preset, image_shape=(s["height"], s["width"]),
                     hfov_deg=s["hfov_deg"], max_substeps=s["max_substeps"])  # fmt: skip
    start = time.perf_counter()
    stats = write_dataset(
        args.out, s["sequences"], s["frames"], s["seed"], args.workers, s["val"], s["oracle"],
        s["voxels"], config, progress=not args.quiet, overwrite=args.overwrite,
    )  # fmt: skip
    seconds = time.perf_counter() - start
    n_events = sum(st["events"] for st in stats.values())
    print(json.dumps({"out": args.out, "sequences": len(stats), "seconds": round(seconds, 1),
                      "events": n_events}))  # fmt: skip
    return stats


if __name__ == "__main__":
    sys.exit(run_cli(main))
