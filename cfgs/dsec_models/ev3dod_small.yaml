# Ev-3DOD-Small on DSEC-3DOD: ev3dod.yaml with the small event encoder.
_BASE_CONFIG_: cfgs/dsec_models/ev3dod.yaml

MODEL:
  EVENT_BACKBONE:
    NAME: EventSmallConv
    NUM_FILTERS: [16, 32, 32]
    OUT_CHANNELS: 32
