# ev3dod_small.yaml (the same checkpoint: checkpoints/ev_synth_models/ev3dod_small.pth) with
# TRACK_FUSION at test: each box's motion blends the V3D-EF head's (from the events of [0, t))
# with its Kalman track's (the online_kalman tracker over the past active frames' stage-1
# boxes), per class and track age (number of updates). The weights are least-squares fits on
# the *training* split's predictions of ev3dod_small.pth (tools/fit_track_fusion.py; bucket
# edges 2, 3, 4, 6 updates, bucket 0 a tentative track); training is unchanged. SCORE_DECAY
# scales each box's score at t by exp(-a * the BEV distance, in metres, between the head's and
# the track's displacement): the rate per class with the highest APH L2 on the training split
# (the same tool). docs/MODEL_ZOO.md (Stage 2) has the figures.
_BASE_CONFIG_: cfgs/ev_synth_models/ev3dod_small.yaml

MODEL:
  TRACK_FUSION:
    HITS_EDGES: [2, 3, 4, 6]
    EVENT_WEIGHT:
      Vehicle:
        TRANSLATION: [1.0, 0.7079, 0.6118, 0.4949, 0.2732]
        HEADING: [0.0, 0.99, 0.9842, 0.9779, 0.9621]
      Pedestrian:
        TRANSLATION: [0.223, 0.8273, 0.6919, 0.5272, 0.356]
        HEADING: [0.0, 0.9981, 0.9969, 1.0, 1.0]
      Cyclist:
        TRANSLATION: [1.0, 0.6956, 0.4574, 0.2649, 0.1289]
        HEADING: [0.0, 1.0, 0.9972, 1.0, 0.9988]
    SCORE_DECAY: {Vehicle: 0.3, Pedestrian: 1.5, Cyclist: 0.3}
