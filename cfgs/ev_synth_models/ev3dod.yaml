# Ev-3DOD (stage 2, the paper's Fig. 2(b)) on the synthetic Ev-Waymo data: the shipped
# stage1_rcnn.yaml detector, frozen (train with --pretrained_model
# checkpoints/ev_synth_models/stage1_rcnn.pth), plus the full event encoder (EventResNetFPN over
# the 5-bin voxel grid, 32 channels at stride 4, as the official 5 -> 32 patch embedding) and the
# V3D-EF head (x_conv3 / x_conv4 voxel-point centroids, 6x6x6 RoI grids, the official radii,
# sample counts; REFERENCE_NOTES section 3). Each training sample carries
# 3 random label times of the ten; test predicts all ten (t = 0 is stage 1's own output).
_BASE_CONFIG_: cfgs/ev_synth_models/stage1_rcnn.yaml

DATA_CONFIG:
  BLIND_TIMES: {train: 3, test: all}
  EVENTS:
    OUTPUT: [voxels]

MODEL:
  NAME: Ev3DOD

  EVENT_BACKBONE:
    # its defaults (python -m pcdet_ev.config --describe EventResNetFPN): STEM_CHANNELS 16,
    # LAYER_NUMS [1, 1, 1, 1], NUM_FILTERS [16, 32, 64, 128], FPN_CHANNELS 32, OUT_CHANNELS 32.
    # Set here, they could not be replaced by ev3dod_small.yaml's encoder (bases merge keys).
    NAME: EventResNetFPN

  EVENT_ROI_HEAD:
    NAME: V3DEFHead
    FUSION: after                # ablations: before | lidar_only | event_only
    NONEMPTY_MASK: True
    MOTION_CONFIDENCE: True
    # p_t = p0: the confidence head trains (LOSS_CONFIG.SCORE_WEIGHT) but does not rescore. The
    # paper's product p0 * p_{0->t} (SCORE_FUSION product; sqrt: the official sqrt(p0 * p))
    # measured 3.3 mAPH L2 lower on the synthetic val (docs/MODEL_ZOO.md, Stage 2).
    SCORE_FUSION: none
    # Not in the paper (docs/MODEL_ZOO.md, Stage 2): TIME_INPUT True tells the head the window
    # length t; MOTION_PARAM rate has it predict a motion per period, scaled by t.
    TIME_INPUT: True
    MOTION_PARAM: rate
    # The official FC widths are 128; 64 keeps the shipped checkpoint (frozen stage 1 + stage 2,
    # float16) under 20 MB: the first shared layer alone is 2 x (216 x 96) x width weights.
    SHARED_FC: [64, 64]
    REG_FC: [64, 64]
    CLS_FC: [64, 64]
    DP_RATIO: 0.3
    ROI_GRID_POOL:
      FEATURES_SOURCE: [x_conv3, x_conv4]
      GRID_SIZE: 6
      POOL_LAYERS:
        x_conv3: {MLPS: [[16, 16], [16, 16]], POOL_RADIUS: [0.8, 1.2], NSAMPLE: [8, 8]}
        x_conv4: {MLPS: [[32, 32], [32, 32]], POOL_RADIUS: [1.2, 2.4], NSAMPLE: [8, 8]}
    TARGET_CONFIG:
      ROI_PER_IMAGE: 48
      REG_TARGET: motion         # the RoI moved rigidly with its object (box: GT at t)
      USE_DETECTIONS: True
      MATCH_IOU: 0.3
      GT_JITTER: {COPIES: 1, CENTER_STD: 0.1, SIZE_STD: 0.05, HEADING_STD: 0.05}
      CONF_IOU_LOW: 0.25         # theta_L
      CONF_IOU_HIGH: 0.75        # theta_H
    LOSS_CONFIG:
      REG_WEIGHT: 1.0            # lambda_1
      CORNER_WEIGHT: 1.0
      SCORE_WEIGHT: 1.0          # lambda_2
      CODE_WEIGHTS: [1.0, 1.0, 1.0, 1.0]

OPTIMIZATION:
  BATCH_SIZE_PER_GPU: 2
  NUM_EPOCHS: 2
  OPTIMIZER: adam_onecycle
  LR: 0.003
  PCT_START: 0.3
