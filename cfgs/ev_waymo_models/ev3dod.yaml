# Ev-3DOD on Ev-Waymo, the paper's stage-2 settings, for a user with the real data and a GPU:
# the frozen cfgs/ev_waymo_models/stage1_rcnn.yaml detector (train.py --pretrained_model <its
# checkpoint>), the full event encoder, the V3D-EF head with the official 128-wide FC layers,
# all nine blind times per training sample (the official Stage-2 loader), and the official
# Waymo stage-2 optimisation: plain adam, LR 1e-3, WD 0.01, 15 epochs, batch 4 per GPU
# (REFERENCE_NOTES section 3). The shipped synthetic recipe is cfgs/ev_synth_models/ev3dod.yaml.
_BASE_CONFIG_: cfgs/ev_waymo_models/stage1_rcnn.yaml

DATA_CONFIG:
  BLIND_TIMES: {train: all, test: all}
  EVENTS:
    SOURCE: voxel         # the official voxel/{N+1:04d}_{j}.npz (raw: grids of raw_events/)
    OUTPUT: [voxels]

MODEL:
  NAME: Ev3DOD

  EVENT_BACKBONE:
    NAME: EventResNetFPN       # defaults: python -m pcdet_ev.config --describe EventResNetFPN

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
      USE_DETECTIONS: True
      MATCH_IOU: 0.3
      GT_JITTER: {COPIES: 1, CENTER_STD: 0.1, SIZE_STD: 0.05, HEADING_STD: 0.05}
      CONF_IOU_LOW: 0.25
      CONF_IOU_HIGH: 0.75
    LOSS_CONFIG:
      REG_WEIGHT: 1.0
      CORNER_WEIGHT: 1.0
      SCORE_WEIGHT: 1.0
      CODE_WEIGHTS: [1.0, 1.0, 1.0, 1.0]

OPTIMIZATION:
  BATCH_SIZE_PER_GPU: 4
  NUM_EPOCHS: 15
  OPTIMIZER: adam
  LR: 0.001
  WEIGHT_DECAY: 0.01
