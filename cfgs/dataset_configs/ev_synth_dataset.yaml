# Synthetic Ev-Waymo (pcdet_ev.datasets.synthetic): the official Ev-Waymo layout, so only the
# path differs from ev_waymo_dataset.yaml. Generate the default dataset (48 train + 16 val
# sequences x 20 frames, 320x240, ~11 min on 2 shared cores) with the GENERATOR settings below:
#   python -m pcdet_ev.datasets.synthetic --cfg cfgs/dataset_configs/ev_synth_dataset.yaml \
#       --out data/ev_synth --workers 2
# (any flag, e.g. --sequences 8, overrides its GENERATOR key; see --help).
_BASE_CONFIG_: cfgs/dataset_configs/ev_waymo_dataset.yaml

DATA_PATH: data/ev_synth
EVENTS:
  TIME_REFERENCE: time_stamp   # the generator writes absolute us (docs/DATASETS.md)

GENERATOR:   # how --cfg generates this dataset (keys: --describe EvWaymoDataset, GENERATOR)
  SEQUENCES: {train: 48, val: 16}
  FRAMES: 20
  SEED: 0
  IMAGE_SHAPE: [240, 320]   # (H, W); events pixel-aligned with image_0
  HFOV_DEG: 70.0
  MAX_SUBSTEPS: 8
  ORACLE: False             # also write sensors at blind times
  VOXELS: False             # also write voxel/*.npz event grids
