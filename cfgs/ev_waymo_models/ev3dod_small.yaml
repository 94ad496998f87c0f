# Ev-3DOD-Small on Ev-Waymo: ev3dod.yaml with the small event encoder.
_BASE_CONFIG_: cfgs/ev_waymo_models/ev3dod.yaml

MODEL:
  EVENT_BACKBONE:
    NAME: EventSmallConv
    NUM_FILTERS: [16, 32, 32]
    OUT_CHANNELS: 32
