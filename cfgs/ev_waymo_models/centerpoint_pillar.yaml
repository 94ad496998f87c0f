# cfgs/ev_synth_models/centerpoint_pillar.yaml on Ev-Waymo: the same modules and keys, the official
# front-half point-cloud range [0, -75.2, -2, 75.2, 75.2, 4] (a BEV map 4x the synthetic one).
_BASE_CONFIG_: cfgs/ev_synth_models/centerpoint_pillar.yaml

DATA_CONFIG:
  _BASE_CONFIG_: cfgs/ev_waymo_models/stage1_dataset.yaml
  # 0.32 m pillars need a grid divisible by the BEV strides' product 4 (OpenPCDet's pillar
  # configs use +-74.88 for the same reason): 236 x 468 pillars
  POINT_CLOUD_RANGE: [0, -74.88, -2, 75.52, 74.88, 4]
  DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True
    - NAME: shuffle_points
      SHUFFLE_ENABLED: {train: True, test: False}
    - NAME: transform_points_to_voxels
      VOXEL_SIZE: [0.32, 0.32, 6.0]
      MAX_POINTS_PER_VOXEL: 20
      MAX_NUMBER_OF_VOXELS: {train: 150000, test: 150000}

MODEL:
  DENSE_HEAD:
    POST_PROCESSING:
      POST_CENTER_LIMIT_RANGE: [-10, -80, -5, 80, 80, 5]
