# Stage 1, RPN option 3 (pillars, no 3D convolution): PillarVFE -> PointPillarScatter ->
# BaseBEVBackbone -> CenterHead at stride 2. Pillars of 0.32 m as OpenPCDet's Waymo
# centerpoint_pillar_1x; the BEV widths are halved and the head runs at stride 2 (not 1) to fit
# the 2-core budget. Everything else as centerpoint_res.yaml.
_BASE_CONFIG_: cfgs/ev_synth_models/centerpoint_res.yaml

DATA_CONFIG:
  DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True
    - NAME: shuffle_points
      SHUFFLE_ENABLED: {train: True, test: False}
    - NAME: transform_points_to_voxels
      VOXEL_SIZE: [0.32, 0.32, 6.0]
      MAX_POINTS_PER_VOXEL: 20
      MAX_NUMBER_OF_VOXELS: {train: 30000, test: 30000}

MODEL:
  VFE:
    NAME: PillarVFE
    WITH_DISTANCE: False
    USE_ABSLOTE_XYZ: True
    USE_NORM: True
    NUM_FILTERS: [64, 64]

  BACKBONE_3D: null

  MAP_TO_BEV:
    NAME: PointPillarScatter
    NUM_BEV_FEATURES: 64

  BACKBONE_2D:
    NAME: BaseBEVBackbone
    LAYER_NUMS: [3, 5, 5]
    LAYER_STRIDES: [1, 2, 2]
    NUM_FILTERS: [32, 64, 128]
    UPSAMPLE_STRIDES: [0.5, 1, 2]
    NUM_UPSAMPLE_FILTERS: [64, 64, 64]

  DENSE_HEAD:
    TARGET_ASSIGNER_CONFIG:
      FEATURE_MAP_STRIDE: 2
