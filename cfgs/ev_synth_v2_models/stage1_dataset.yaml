# World v2 (cfgs/dataset_configs/ev_synth_v2_dataset.yaml) as the stage-1 (active-time)
# detector reads it: no events, only the t = 0 labels. The city's labels spread over the
# camera's 70 degrees (|y| <= 38.4 m holds 99.9 % of the default dataset's boxes at t = 0, x
# 6.8..75 m), so the BEV map is twice world v1's corridor. Voxels, z range and augmentation as
# cfgs/ev_synth_models/stage1_dataset.yaml.
_BASE_CONFIG_: cfgs/dataset_configs/ev_synth_v2_dataset.yaml

POINT_CLOUD_RANGE: [0, -38.4, -2, 76.8, 38.4, 4]
BLIND_TIMES: {train: [0.0], test: [0.0]}
EVENTS:
  OUTPUT: []            # the active-time detector reads no events

DATA_AUGMENTOR:
  DISABLE_AUG_LIST: [placeholder]
  AUG_CONFIG_LIST:
    - NAME: random_world_flip
      ALONG_AXIS_LIST: [x]
    - NAME: random_world_rotation
      WORLD_ROT_ANGLE: [-0.2, 0.2]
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
