# Stage 1 on DSEC-3DOD: cfgs/ev_synth_models/stage1_rcnn.yaml's modules on the official DSEC
# range [0, -52.8, -2, 52.8, 52.8, 4] and its two classes (Vehicle, Pedestrian); the official
# DSEC stage-1 optimisation (adam_onecycle, LR 1e-3, batch 3 per GPU; REFERENCE_NOTES section 3).
_BASE_CONFIG_: cfgs/ev_synth_models/stage1_rcnn.yaml

CLASS_NAMES: [Vehicle, Pedestrian]

DATA_CONFIG:
  _BASE_CONFIG_: cfgs/dsec_models/stage1_dataset.yaml

MODEL:
  DENSE_HEAD:
    CLASS_NAMES_EACH_HEAD: [[Vehicle, Pedestrian]]
    POST_PROCESSING:
      POST_CENTER_LIMIT_RANGE: [-10, -60, -5, 60, 60, 5]

OPTIMIZATION:
  BATCH_SIZE_PER_GPU: 3
  NUM_EPOCHS: 50
  LR: 0.001
