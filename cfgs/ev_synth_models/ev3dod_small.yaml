# Ev-3DOD-Small: ev3dod.yaml with the small event encoder (EventSmallConv: two stride-2 3x3
# blocks and one at stride 4, 32 channels); the same frozen stage 1 and V3D-EF head.
_BASE_CONFIG_: cfgs/ev_synth_models/ev3dod.yaml

MODEL:
  EVENT_BACKBONE:
    NAME: EventSmallConv
    NUM_FILTERS: [16, 32, 32]
    OUT_CHANNELS: 32
