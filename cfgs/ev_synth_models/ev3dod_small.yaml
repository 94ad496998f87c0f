# Ev-3DOD-Small, as the paper's supplement describes it: ev3dod.yaml with a small event encoder
# (EventSmallConv: two stride-2 3x3 blocks and one at stride 4, 32 channels), fewer pooling
# layers (one level, x_conv4, one radius) and a coarser RoI grid (4 x 4 x 4 instead of 6 x 6 x
# 6); the same frozen stage 1. Its V3D-EF head is told t (TIME_INPUT) and predicts a rate
# (MOTION_PARAM rate), and its motion losses weigh 5x the confidence loss (docs/MODEL_ZOO.md,
# Stage 2).
_BASE_CONFIG_: cfgs/ev_synth_models/ev3dod.yaml

MODEL:
  EVENT_BACKBONE:
    NAME: EventSmallConv
    NUM_FILTERS: [16, 32, 32]
    OUT_CHANNELS: 32

  EVENT_ROI_HEAD:
    # not in the paper (docs/MODEL_ZOO.md, Stage 2): the head is told the window length t and
    # predicts a motion per period, scaled by t
    TIME_INPUT: True
    MOTION_PARAM: rate
    LOSS_CONFIG:
      # lambda_1 = 5 (the paper: 1): the confidence BCE (about 0.6) otherwise dominates the
      # shared layers' gradient over the motion smooth-L1 (about 0.05)
      REG_WEIGHT: 5.0
      CORNER_WEIGHT: 5.0
    ROI_GRID_POOL:
      FEATURES_SOURCE: [x_conv4]
      GRID_SIZE: 4
      POOL_LAYERS:
        x_conv4: {MLPS: [[32, 32]], POOL_RADIUS: [1.2], NSAMPLE: [16]}
