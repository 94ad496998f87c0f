# Stage 1, RPN option 1 (SECOND / CenterPoint): MeanVFE -> VoxelBackBone8x NUM_FILTERS
# [8, 16, 32, 64] -> HeightCompression -> BaseBEVBackbone -> CenterHead. Everything else as
# centerpoint_res.yaml: only the 3D backbone's NAME and keys change.
_BASE_CONFIG_: cfgs/ev_synth_models/centerpoint_res.yaml

MODEL:
  BACKBONE_3D:
    NAME: VoxelBackBone8x
    CHANNELS: [8, 16, 32, 64]
    NUM_OUT_FEATURES: 64      # HeightCompression's 128 = 64 x depth 2
