# Ev-Waymo (official layout; the synthetic generator writes the same). Values from the official
# Ev-3DOD data config (REFERENCE_NOTES, "Point cloud range and voxels"). The loader that reads
# them is pcdet_ev.datasets.ev_waymo.EvWaymoDataset (its module docstring lists every key).
DATASET: EvWaymoDataset
DATA_PATH: data/ev_waymo

POINT_CLOUD_RANGE: [0, -75.2, -2, 75.2, 75.2, 4]   # front half: the camera's field of view
CLASS_NAMES: [Vehicle, Pedestrian, Cyclist]

DATA_SPLIT: {train: train, test: val}
BLIND_TIMES: {train: all, test: all}   # t = 0, 0.1, ..., 0.9; or an int k (random k), or a list
LABEL_STEPS: 10                        # label times per 100 FPS info (len(annos)); checked
DROP_LAST_FRAME: True                  # as the official Stage-2 loader (infos[:-1])
SEED: 0                                # per-sample streams: (SEED, epoch, index)

EVENTS:
  NUM_BINS: 5
  NORMALIZE: True
  SOURCE: raw                # raw: grids of raw_events/NNNN.npz on the fly; voxel: voxel/*.npz
  OUTPUT: [voxels]           # what samples carry: voxels (event_voxels) and / or events (raw)
  PERIOD_US: 100000          # active period (10 Hz)
  # time_stamp: event t absolute (the window starts at the info's time_stamp); interval: t start
  # at 0 in each file; auto: whichever the file's times fall in (the clock of the real Ev-Waymo
  # raw events is not documented; a file in neither is an error)
  TIME_REFERENCE: auto

DATA_AUGMENTOR:              # the official Stage-2 config (REFERENCE_NOTES "Training sample")
  DISABLE_AUG_LIST: [placeholder]
  AUG_CONFIG_LIST:
    - NAME: random_world_flip
      ALONG_AXIS_LIST: [x]
    - NAME: random_world_rotation
      WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
    - NAME: random_world_scaling
      WORLD_SCALE_RANGE: [0.95, 1.05]
    - NAME: random_world_translation
      NOISE_TRANSLATE_STD: 0.5   # official key STD: 0.5 (read too); x, y and z

POINT_FEATURE_ENCODING:
  encoding_type: absolute_coordinates_encoding
  used_feature_list: [x, y, z, intensity]
  src_feature_list: [x, y, z, intensity]

DATA_PROCESSOR:
  - NAME: mask_points_and_boxes_outside_range
    REMOVE_OUTSIDE_BOXES: True
  - NAME: shuffle_points
    SHUFFLE_ENABLED: {train: True, test: False}
  - NAME: transform_points_to_voxels
    VOXEL_SIZE: [0.1, 0.1, 0.15]
    MAX_POINTS_PER_VOXEL: 5
    MAX_NUMBER_OF_VOXELS: {train: 150000, test: 200000}
