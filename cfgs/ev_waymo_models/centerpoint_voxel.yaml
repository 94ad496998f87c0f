# cfgs/ev_synth_models/centerpoint_voxel.yaml on Ev-Waymo: the same modules and keys, the official
# front-half point-cloud range [0, -75.2, -2, 75.2, 75.2, 4] (a BEV map 4x the synthetic one).
_BASE_CONFIG_: cfgs/ev_synth_models/centerpoint_voxel.yaml

DATA_CONFIG:
  _BASE_CONFIG_: cfgs/ev_waymo_models/stage1_dataset.yaml

MODEL:
  DENSE_HEAD:
    POST_PROCESSING:
      POST_CENTER_LIMIT_RANGE: [-10, -80, -5, 80, 80, 5]
