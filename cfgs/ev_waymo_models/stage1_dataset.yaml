# Ev-Waymo as the stage-1 (active-time) detector reads it, on the paper's settings (the official
# det_dataset_cfgs/waymo_one_sweep_mm.yaml): the official root (DATA_PATH data/waymo with the
# sequences in waymo_processed_data_v4/; a root without that folder works too), the front-half
# range and voxels of cfgs/dataset_configs/ev_waymo_dataset.yaml, the 1920 x 1280 camera at
# IMAGE_SCALE 0.5, points [x, y, z] (no intensity), no events, only the t = 0 labels.
_BASE_CONFIG_: cfgs/dataset_configs/ev_waymo_dataset.yaml

DATA_PATH: data/waymo
PROCESSED_DATA_TAG: waymo_processed_data_v4
IMAGE_SCALE: 0.5

POINT_FEATURE_ENCODING:
  encoding_type: absolute_coordinates_encoding
  used_feature_list: [x, y, z]
  src_feature_list: [x, y, z]

BLIND_TIMES: {train: [0.0], test: [0.0]}
EVENTS:
  OUTPUT: []            # the active-time detector reads no events
