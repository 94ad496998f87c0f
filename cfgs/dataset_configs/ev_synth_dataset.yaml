# Synthetic Ev-Waymo (pcdet_ev.datasets.synthetic): the official Ev-Waymo layout, so only the
# path differs from ev_waymo_dataset.yaml. Generate the default dataset (48 train + 16 val
# sequences x 20 frames, 320x240, ~11 min on 2 shared cores) with
#   python -m pcdet_ev.datasets.synthetic --out data/ev_synth --sequences 64 --val 16 \
#       --frames 20 --seed 0 --workers 2
_BASE_CONFIG_: cfgs/dataset_configs/ev_waymo_dataset.yaml

DATA_PATH: data/ev_synth
EVENTS:
  TIME_REFERENCE: time_stamp   # the generator writes absolute us (docs/DATASETS.md)

GENERATOR:   # the settings the default dataset was generated with (documentation, not read)
  SEQUENCES: {train: 48, val: 16}
  FRAMES: 20
  SEED: 0
  IMAGE_SHAPE: [240, 320]   # (H, W); events pixel-aligned with image_0
  HFOV_DEG: 70.0
  MAX_SUBSTEPS: 8
