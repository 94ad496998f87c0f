# DSEC-3DOD (official layout). Values from the official Ev-3DOD Stage-2 data config
# (Stage2/detection/tools/cfgs/det_dataset_cfgs/dsec_one_sweep_mm_image0.5_event0.5.yaml) and
# loader (Stage2/.../datasets/dsec/dsec_dataset.py). The loader that reads them is
# pcdet_ev.datasets.dsec3dod.DSEC3DODDataset (its module docstring lists every key).
DATASET: DSEC3DODDataset
DATA_PATH: data/dsec_detection

POINT_CLOUD_RANGE: [0, -52.8, -2, 52.8, 52.8, 4]
CLASS_NAMES: [Vehicle, Pedestrian]

DATA_SPLIT: {train: train, test: val}
SPLIT_FILE: detection_{split}_sample_new.txt   # under DATA_PATH, as the official loader
INFO_SUFFIX: _interpolate_lidar_check.pkl      # 100 FPS infos ({seq}/{seq}<suffix>)
BLIND_TIMES: {train: all, test: all}   # t = 0, 0.1, ..., 0.9; or an int k (random k), or a list
LABEL_STEPS: 10                        # label times per 100 FPS info (len(annos)); checked
DROP_LAST_FRAME: True                  # as the official Stage-2 loader (infos[:-1])
SEED: 0                                # per-sample streams: (SEED, epoch, index)

PCD_SOURCE: both       # disparity (flag 0) + lidar (flag 1), as the Stage-2 loader; or one
MAX_DIST: null         # xy-norm cut in m; off in Stage 2 (Stage 1: 51 = its MAX_DIST 50 + 1)
IMAGE_SCALE: 0.5       # image resized (bilinear) and K scaled
EVENT_SCALE: 0.5       # event grids resized (nearest) from the 640 x 480 sensor

EVENTS:
  NUM_BINS: 5
  NORMALIZE: True
  SOURCE: voxel              # voxel: voxel/{M}_{j}.npz (official); raw: raw_events/{M}.npy; h5
  OUTPUT: [voxels]           # voxels (event_voxels) and / or events (raw; SOURCE raw or h5)
  PERIOD_US: 100000          # active period (10 Hz)
  TIME_REFERENCE: auto       # raw: time_stamp (absolute t), interval (t from 0) or auto (either)
  SENSOR_SIZE: [480, 640]    # DSEC event camera (H, W)
  FILE_INDEX_OFFSET: 2       # M = int(event_0_path basename[:6]) + 2 (official voxel naming)
  H5_PATH: '{seq}/events/left/events.h5'   # SOURCE h5: raw DSEC file, under DATA_PATH
  RECTIFY_MAP_PATH: null     # e.g. '{seq}/events/left/rectify_map.h5'; null: no rectification
  H5_TIME_OFFSET_US: 0       # added to the info time_stamp (DSEC clock) to start the window

DATA_AUGMENTOR:              # the official Stage-2 config, as ev_waymo_dataset.yaml
  DISABLE_AUG_LIST: [placeholder]
  AUG_CONFIG_LIST:
    - NAME: random_world_flip
      ALONG_AXIS_LIST: [x]
    - NAME: random_world_rotation
      WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
    - NAME: random_world_scaling
      WORLD_SCALE_RANGE: [0.95, 1.05]
    - NAME: random_world_translation
      NOISE_TRANSLATE_STD: 0.5   # official key STD: 0.5; x, y and z

POINT_FEATURE_ENCODING:
  encoding_type: absolute_coordinates_encoding
  used_feature_list: [x, y, z, intensity]
  src_feature_list: [x, y, z, intensity]   # intensity = source flag (0 disparity, 1 LiDAR)

DATA_PROCESSOR:
  - NAME: mask_points_and_boxes_outside_range
    REMOVE_OUTSIDE_BOXES: True
  - NAME: shuffle_points
    SHUFFLE_ENABLED: {train: True, test: False}
  - NAME: transform_points_to_voxels
    VOXEL_SIZE: [0.1, 0.1, 0.15]
    MAX_POINTS_PER_VOXEL: 5
    MAX_NUMBER_OF_VOXELS: {train: 150000, test: 200000}
