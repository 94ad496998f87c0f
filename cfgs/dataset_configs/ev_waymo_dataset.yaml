# Ev-Waymo (official layout; the synthetic generator writes the same). Values from the official
# Ev-3DOD data config (REFERENCE_NOTES, "Point cloud range and voxels"). The loader that reads
# them (EvWaymoDataset) comes with the data issue.
DATASET: EvWaymoDataset
DATA_PATH: data/ev_waymo

POINT_CLOUD_RANGE: [0, -75.2, -2, 75.2, 75.2, 4]   # front half: the camera's field of view
CLASS_NAMES: [Vehicle, Pedestrian, Cyclist]

DATA_SPLIT: {train: train, test: val}
BLIND_TIMES: {train: all, test: all}   # t = 0, 0.1, ..., 0.9 of every interval

EVENTS:
  NUM_BINS: 5
  NORMALIZE: True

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
