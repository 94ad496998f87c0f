# ev3dod.yaml (the same checkpoint: checkpoints/ev_synth_models/ev3dod.pth) with TRACK_FUSION
# at test: each box's motion blends the V3D-EF head's (from the events of [0, t)) with its
# Kalman track's (the online_kalman tracker over the past active frames' stage-1 boxes), per
# class and track age (number of updates). The weights are least-squares fits on the
# *training* split's predictions of ev3dod.pth (tools/fit_track_fusion.py; bucket edges 2, 3,
# 4, 6 updates, bucket 0 a tentative track); training is unchanged. SCORE_DECAY scales each
# box's score at t by exp(-a * the BEV distance, in metres, between the head's and the track's
# displacement): the rate per class with the highest APH L2 on the training split (the same
# tool). docs/MODEL_ZOO.md (Stage 2) has the figures.
_BASE_CONFIG_: cfgs/ev_synth_models/ev3dod.yaml

MODEL:
  TRACK_FUSION:
    HITS_EDGES: [2, 3, 4, 6]
    EVENT_WEIGHT:
      Vehicle:
        TRANSLATION: [1.0, 0.8078, 0.7118, 0.6078, 0.3332]
        HEADING: [0.0, 0.9901, 0.9841, 0.9785, 0.9615]
      Pedestrian:
        TRANSLATION: [0.2669, 0.8401, 0.6991, 0.5299, 0.3721]
        HEADING: [0.0, 0.9979, 0.9971, 1.0, 1.0]
      Cyclist:
        TRANSLATION: [1.0, 0.7674, 0.527, 0.3357, 0.1474]
        HEADING: [0.0, 1.0, 0.9966, 0.9998, 0.998]
    SCORE_DECAY: {Vehicle: 0.3, Pedestrian: 1.5, Cyclist: 0.3}
