"""Which of OpenPCDet's model configs build on pcdet_ev, and why the others do not.

    python tools/check_openpcdet_zoo.py OPENPCDET/tools/cfgs/waymo_models --data_path DIR \
        [--train_step] [--out table.md]

For each `*.yaml` of the folder (its `_BASE_CONFIG_` resolved from OpenPCDet's `tools/`), the
MODEL section is built with `build_network` on an Ev-Waymo-layout dataset at `--data_path`
(`--dataset_cfg`, default `cfgs/dataset_configs/ev_waymo_dataset.yaml`, with the config's
POINT_CLOUD_RANGE and DATA_PROCESSOR, events off, t = 0 only), and with `--train_step` one
training iteration and one eval forward run. Prints a Markdown table, one line per config:
`builds` / `trains` or the first error, in one line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Tuple

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from pcdet_ev.utils.cli import run_cli  # noqa: E402

CLASS_NAMES = ["Vehicle", "Pedestrian", "Cyclist"]


def _one_line(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return text if len(text) <= 220 else text[:217] + "..."


def _dataset(data_path: Path, dataset_cfg: Path, data_cfg, training: bool):
    from pcdet_ev.config import load_config
    from pcdet_ev.datasets import EvWaymoDataset

    cfg = load_config(dataset_cfg)
    cfg.DATA_PATH = str(data_path)
    cfg.EVENTS.OUTPUT = []
    cfg.BLIND_TIMES = {"train": [0.0], "test": [0.0]}
    for key in ("POINT_CLOUD_RANGE", "DATA_PROCESSOR", "TRAIN_WITH_SPEED"):
        if key in data_cfg:
            cfg[key] = data_cfg[key]
    return EvWaymoDataset(dataset_cfg=cfg, class_names=CLASS_NAMES, training=training)


def check_config(
    path: Path, data_path: Path, dataset_cfg: Path, train_step: bool
) -> Tuple[str, str]:
    """(status, detail) of one OpenPCDet config: 'trains', 'builds' or 'fails'."""
    import torch

    from pcdet_ev.config import load_config
    from pcdet_ev.datasets import DatasetTemplate
    from pcdet_ev.models import build_network, load_data_to_gpu

    try:
        cfg = load_config(path)
        train_set = _dataset(data_path, dataset_cfg, cfg.DATA_CONFIG, True)
        torch.manual_seed(0)
        model = build_network(cfg.MODEL, len(CLASS_NAMES), train_set)
    except Exception as exc:  # the first error of any kind is the answer
        return "fails", _one_line(exc)
    if not train_step:
        return "builds", cfg.MODEL.NAME
    try:
        model.train()
        batch = load_data_to_gpu(DatasetTemplate.collate_batch([train_set[0]]), "cpu")
        ret, _, _ = model(batch)
        ret["loss"].backward()
        model.eval()
        test_set = _dataset(data_path, dataset_cfg, cfg.DATA_CONFIG, False)
        batch = load_data_to_gpu(DatasetTemplate.collate_batch([test_set[0]]), "cpu")
        with torch.no_grad():
            model(batch)
    except Exception as exc:
        return "builds", "train step: " + _one_line(exc)
    return "trains", f"{cfg.MODEL.NAME}, loss {float(ret['loss'].detach()):.3f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cfg_dir", type=Path, help="OpenPCDet's tools/cfgs/waymo_models")
    parser.add_argument("--data_path", type=Path, required=True, help="an Ev-Waymo-layout root")
    parser.add_argument(
        "--dataset_cfg",
        type=Path,
        default=REPO / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml",
        help="the dataset config of --data_path (world v2: ev_synth_v2_dataset.yaml)",
    )
    parser.add_argument("--train_step", action="store_true", help="also train one step")
    parser.add_argument("--out", type=Path, help="also write the table here")
    args = parser.parse_args(argv)
    if not args.cfg_dir.is_dir():
        raise FileNotFoundError(f"{args.cfg_dir}: not a folder of OpenPCDet configs")
    import torch

    torch.set_num_threads(1)
    files = sorted(args.cfg_dir.glob("*.yaml"))
    rows = ["| config | status | detail |", "|---|---|---|"]
    counts = {"trains": 0, "builds": 0, "fails": 0}
    for path in files:
        status, detail = check_config(path, args.data_path, args.dataset_cfg, args.train_step)
        counts[status] += 1
        rows.append(f"| {path.stem} | {status} | {detail.replace('|', '/')} |")
        print(rows[-1], flush=True)
    summary = (
        f"{counts['trains'] + counts['builds']} of {len(files)} build"
        + (f" ({counts['trains']} train a step)" if args.train_step else "")
        + f", {counts['fails']} fail"
    )
    table = "\n".join(rows + ["", summary])
    print(summary)
    if args.out:
        args.out.write_text(table + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
