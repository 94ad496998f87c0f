# The synthetic Ev-Waymo data as the stage-1 (active-time) detector reads it: no events, only
# the t = 0 labels, and a point-cloud range fitted to the generator's road corridor (every GT
# box of the default dataset lies in x 1.9..75 m, y -10.7..14.2 m), so the BEV map is a quarter
# of Ev-Waymo's front half. Voxels and z range as the official Ev-3DOD data config.
_BASE_CONFIG_: cfgs/dataset_configs/ev_synth_dataset.yaml

POINT_CLOUD_RANGE: [0, -19.2, -2, 76.8, 19.2, 4]
BLIND_TIMES: {train: [0.0], test: [0.0]}
EVENTS:
  OUTPUT: []            # the active-time detector reads no events

DATA_AUGMENTOR:
  DISABLE_AUG_LIST: [placeholder]
  AUG_CONFIG_LIST:
    - NAME: random_world_flip
      ALONG_AXIS_LIST: [x]
    - NAME: random_world_rotation
      WORLD_ROT_ANGLE: [-0.2, 0.2]     # +-11 deg: the corridor is 38 m wide, 77 m long
    - NAME: random_world_scaling
      WORLD_SCALE_RANGE: [0.95, 1.05]
    - NAME: random_world_translation
      NOISE_TRANSLATE_STD: 0.5

DATA_PROCESSOR:
  - NAME: mask_points_and_boxes_outside_range
    REMOVE_OUTSIDE_BOXES: True
  - NAME: shuffle_points
    SHUFFLE_ENABLED: {train: True, test: False}
  - NAME: transform_points_to_voxels
    VOXEL_SIZE: [0.1, 0.1, 0.15]
    MAX_POINTS_PER_VOXEL: 5
    MAX_NUMBER_OF_VOXELS: {train: 60000, test: 80000}
