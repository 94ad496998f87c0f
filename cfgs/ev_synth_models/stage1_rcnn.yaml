# Stage 1 with refinement (the paper's Fig. 2(a), LoGoNet-style on a CPU): the
# centerpoint_res.yaml RPN, a ResNet-FPN image encoder (stride 4) and the RGB-LiDAR RoI head:
# 6x6x6 RoI grids pooled from the voxel-point centroids of x_conv3 / x_conv4 (the official
# radii and sample counts) and image features sampled at the projected grid points, fused after
# pooling; IoU-guided confidence and residual box refinement. The FC widths are the official
# Ev-3DOD head's 128 (REFERENCE_NOTES section 3).
_BASE_CONFIG_: cfgs/ev_synth_models/centerpoint_res.yaml

MODEL:
  IMAGE_BACKBONE:
    NAME: ResNetFPN
    OUT_CHANNELS: 32

  DENSE_HEAD:
    POST_PROCESSING:
      NMS_CONFIG:
        NMS_POST_MAXSIZE: 256     # proposals per frame handed to the RoI head

  ROI_HEAD:
    NAME: RGBLiDARRoIHead
    CLASS_AGNOSTIC: True
    SHARED_FC: [128, 128]
    CLS_FC: [128, 128]
    REG_FC: [128, 128]
    DP_RATIO: 0.3
    ROI_GRID_POOL:
      FEATURES_SOURCE: [x_conv3, x_conv4]
      GRID_SIZE: 6
      POOL_LAYERS:
        x_conv3: {MLPS: [[16, 16], [16, 16]], POOL_RADIUS: [0.8, 1.2], NSAMPLE: [8, 8]}
        x_conv4: {MLPS: [[32, 32], [32, 32]], POOL_RADIUS: [1.2, 2.4], NSAMPLE: [8, 8]}
    IMAGE_FUSION: {ENABLED: True, MLPS: [32], POOL: concat}
    TARGET_CONFIG:
      BOX_CODER: ResidualCoder
      ROI_PER_IMAGE: 64
      FG_RATIO: 0.5
      SAMPLE_ROI_BY_EACH_CLASS: True
      CLS_SCORE_TYPE: roi_iou
      CLS_FG_THRESH: 0.75
      CLS_BG_THRESH: 0.25
      CLS_BG_THRESH_LO: 0.1
      HARD_BG_RATIO: 0.8
      REG_FG_THRESH: 0.55
    LOSS_CONFIG:
      CLS_LOSS: BinaryCrossEntropy
      REG_LOSS: smooth-l1
      CORNER_LOSS_REGULARIZATION: True
      LOSS_WEIGHTS:
        rcnn_cls_weight: 1.0
        rcnn_reg_weight: 1.0
        rcnn_corner_weight: 1.0
        code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

  POST_PROCESSING:
    RECALL_THRESH_LIST: [0.3, 0.5, 0.7]
    SCORE_THRESH: 0.1
    ROI_SCORE_FUSION: sqrt        # LoGoNet / Ev-3DOD: sqrt(sigmoid(iou) * roi_score)
    EVAL_METRIC: waymo
    NMS_CONFIG:
      MULTI_CLASSES_NMS: False
      NMS_TYPE: nms_gpu
      NMS_THRESH: 0.7
      NMS_PRE_MAXSIZE: 4096
      NMS_POST_MAXSIZE: 500
