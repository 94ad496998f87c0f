# Synthetic Ev-Waymo, world v2 (pcdet_ev.datasets.synthetic, docs/DATASETS.md "World v2"): a
# street grid with 4-way and T intersections, signals, corners and side streets; traffic that
# follows lanes through turns, follows, queues, brakes and starts; pedestrians on sidewalks and
# crosswalks, some stepping out from behind parked vans and trucks; a turning ego; actors built
# of several solids; a 640 x 480 camera and a causal event camera sampled at <= 1 px of motion
# per pixel sample; labels only where the LiDAR sees an object. The official Ev-Waymo layout,
# as v1. Generate it with:
#   python -m pcdet_ev.datasets.synthetic --cfg cfgs/dataset_configs/ev_synth_v2_dataset.yaml \
#       --out data/ev_synth_v2 --workers 2
_BASE_CONFIG_: cfgs/dataset_configs/ev_synth_dataset.yaml

DATA_PATH: data/ev_synth_v2

GENERATOR:
  VERSION: 2
  SEQUENCES: {train: 9, val: 3}
  FRAMES: 64
  SEED: 0
  IMAGE_SHAPE: [480, 640]   # (H, W); f = 457 px at HFOV_DEG 70
  HFOV_DEG: 70.0
  ORACLE: False
  VOXELS: False
LABEL_FRAME: sensor_at_t   # world v2 writes blind-time labels in the LiDAR frame at t
