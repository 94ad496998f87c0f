# Ev-3DOD on DSEC-3DOD, the paper's settings: the frozen cfgs/dsec_models/stage1_rcnn.yaml
# detector, the full event encoder over the official 0.5-scaled voxel grids and the V3D-EF head
# as cfgs/ev_waymo_models/ev3dod.yaml, with the confidence loss ON (lambda_2 = 1: the official
# DSEC config's zero weight leaves the confidence head untrained, REFERENCE_NOTES section 3) and
# the official DSEC stage-2 optimisation: adam_onecycle, LR 1e-3, 10 epochs, batch 3 per GPU.
_BASE_CONFIG_: cfgs/dsec_models/stage1_rcnn.yaml

DATA_CONFIG:
  BLIND_TIMES: {train: all, test: all}
  EVENTS:
    OUTPUT: [voxels]

MODEL:
  NAME: Ev3DOD

  EVENT_BACKBONE:
    NAME: EventResNetFPN

  EVENT_ROI_HEAD:
    NAME: V3DEFHead
    FUSION: after
    NONEMPTY_MASK: True
    MOTION_CONFIDENCE: True
    SCORE_FUSION: product
    SHARED_FC: [128, 128]
    REG_FC: [128, 128]
    CLS_FC: [128, 128]
    DP_RATIO: 0.3
    ROI_GRID_POOL:
      FEATURES_SOURCE: [x_conv3, x_conv4]
      GRID_SIZE: 6
      POOL_LAYERS:
        x_conv3: {MLPS: [[16, 16], [16, 16]], POOL_RADIUS: [0.8, 1.2], NSAMPLE: [8, 8]}
        x_conv4: {MLPS: [[32, 32], [32, 32]], POOL_RADIUS: [1.2, 2.4], NSAMPLE: [8, 8]}
    TARGET_CONFIG:
      ROI_PER_IMAGE: 128
      CONF_IOU_LOW: 0.25
      CONF_IOU_HIGH: 0.75
    LOSS_CONFIG:
      REG_WEIGHT: 1.0
      CORNER_WEIGHT: 1.0
      SCORE_WEIGHT: 1.0

OPTIMIZATION:
  BATCH_SIZE_PER_GPU: 3
  NUM_EPOCHS: 10
  OPTIMIZER: adam_onecycle
  LR: 0.001
