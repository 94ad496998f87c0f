# DSEC-3DOD as the stage-1 (active-time) detector reads it: the official range and voxels
# (cfgs/dataset_configs/dsec3dod_dataset.yaml), no events, only the t = 0 labels.
_BASE_CONFIG_: cfgs/dataset_configs/dsec3dod_dataset.yaml

BLIND_TIMES: {train: [0.0], test: [0.0]}
EVENTS:
  OUTPUT: []
