"""Print a resolved config, or the keys a registered module reads (works from any cwd).

    python tools/print_config.py cfgs/ev_synth_models/ev3dod.yaml --set MODEL.EVENT_ROI_HEAD.X 4
    python tools/print_config.py --describe CenterHead

A config is loaded as every tool loads it (`pcdet_ev.config.load_config`: every _BASE_CONFIG_,
the --set overrides, CUSTOM_IMPORTS, and the DATA_CONFIG / MODEL / OPTIMIZATION keys checked
against the classes they name). A bad config prints one `error: ...` line naming the file and
the key, and exits with code 2 (--debug: with the traceback).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from pcdet_ev.config import ConfigError, add_set_argument, config_to_yaml, load_config
from pcdet_ev.utils.cli import add_debug_argument, run_cli


def describe_registered(name: str) -> str:
    """The declared keys of every registered module called `name` (any registry)."""
    from pcdet_ev.datasets.dataset_config import describe_dataset
    from pcdet_ev.models.module_config import describe_module
    from pcdet_ev.registry import REGISTRIES

    found = [(kind, reg.get(name)) for kind, reg in REGISTRIES.items() if name in reg]
    if not found:
        known = sorted({n for reg in REGISTRIES.values() for n in reg.names()})
        raise ConfigError(f"no registered module {name!r} (known: {', '.join(known)})")
    return "\n".join(
        f"[{kind}] {(describe_dataset if kind == 'DATASET' else describe_module)(cls)}"
        for kind, cls in found
    )


def main(argv: Sequence[str]) -> None:
    parser = argparse.ArgumentParser(
        prog="tools/print_config.py",
        description="Print a config with every _BASE_CONFIG_ and --set override applied.",
    )
    parser.add_argument("cfg_file", nargs="?", help="YAML config file")
    parser.add_argument(
        "--describe", metavar="NAME", help="print the config keys a registered module reads"
    )
    add_debug_argument(parser)
    add_set_argument(parser)
    args = parser.parse_args(argv)
    if args.describe:
        sys.stdout.write(describe_registered(args.describe) + "\n")
        return
    if args.cfg_file is None:
        parser.error("give a config file (or --describe NAME)")
    sys.stdout.write(
        config_to_yaml(load_config(args.cfg_file, args.set_cfgs, args.strict_official))
    )


if __name__ == "__main__":
    sys.exit(run_cli(main))
