# Precision sweep of issue #13: the original DSO beside our dso and flownorm methods on 8
# rendered 640x480 sequences with scripted motion (synth kind 'scripted', docs/renderer.md)
# and the photometric effects on. Seeds 101-108 and these trajectories were not used for
# tuning. Mean speeds 0.3-0.9 m/s, peak rotation 20-55 deg/s, slow-downs to near standstill
# while turning, rotation-dominant stretches, near (1.3 m) and far (5-7 m) walls.
#
#   export DSO_DATASET=/path/to/dso/build/bin/dso_dataset   # or --set dso_cpp.binary=...
#   nice -n 10 python -m flownorm_vo.cli experiment configs/experiments/precision_sweep.yaml \
#       --out runs/precision --set 'skips=[1,2,4]'
#   python -m flownorm_vo.cli report runs/precision
#
# The report gives per sequence and skip: ATE of every tracked frame (ours trajectory.txt,
# DSO the per-frame poses of sampleoutput=1) and of the keyframes (keyframes.txt /
# result.txt), e_align, scale drift (e_s, segments of 20 % of the path) and losses.
experiment: skip_sweep
name: precision_sweep
methods: [dso-cpp, dso, flownorm]
flow_sources: [dis]
skips: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
repetitions: 1
seed: 0
dso_cpp:
  binary: $DSO_DATASET
  preset: 0
config:
  dataset: {prefetch: 2}
  evaluation: {segment_fraction: 0.2}

datasets:
  # the scale-collapse motion of issue #13 case C: 0.8 m/s, then 0.1 m/s turning 30 deg/s
  - name: p1-slowturn
    preset: handheld_room
    seed: 101
    frames: 400
    render:
      photometric: &photo_mild  # YAML anchor, reused below
        response: gamma
        gamma: 1.8
        vignette: 0.3
        exposure_ms: 10.0
        exposure_stops: 0.5
        exposure_period_s: 5.0
        noise_std: 0.8
        shot_noise: 0.02
      trajectory:
        kind: scripted
        waypoints: &loop [[-2.2, 0.1, -1.3], [2.2, -0.1, -1.3], [2.2, 0.1, 1.3], [-2.2, -0.1, 1.3]]
        closed: true
        start_yaw_deg: 60.0
        ramp_s: 0.6
        segments:
          - {duration: 1.5, speed_mps: 0.3}
          - {duration: 3.0, speed_mps: 0.8, yaw_rate_dps: 10.0}
          - {duration: 3.5, speed_mps: 0.1, yaw_rate_dps: 30.0}
          - {duration: 2.5, speed_mps: 0.8, yaw_rate_dps: -15.0}
          - {duration: 3.0, speed_mps: 0.6, yaw_rate_dps: 5.0, pitch_rate_dps: -3.0}
  # slow, looking sideways across the room (case A's kind of motion)
  - name: p2-sideways
    preset: handheld_room
    seed: 102
    frames: 360
    render:
      photometric: &photo_hard
        response: filmic
        filmic_a: 3.0
        vignette: 0.45
        exposure_ms: 8.0
        exposure_stops: 1.0
        exposure_period_s: 4.0
        noise_std: 1.5
        shot_noise: 0.05
      trajectory:
        kind: scripted
        waypoints: *loop
        closed: true
        start_yaw_deg: 0.0
        ramp_s: 0.8
        segments:
          - {duration: 2.0, speed_mps: 0.25, yaw_rate_dps: 4.0}
          - {duration: 3.0, speed_mps: 0.35, yaw_rate_dps: -6.0, pitch_rate_dps: 3.0}
          - {duration: 2.0, speed_mps: 0.3, yaw_rate_dps: 20.0}
          - {duration: 3.0, speed_mps: 0.35, yaw_rate_dps: -8.0, pitch_rate_dps: -3.0}
          - {duration: 2.0, speed_mps: 0.3, yaw_rate_dps: 5.0}
  # looking ahead down the long axis: the wall comes from 6.5 m to 1.5 m
  - name: p3-ahead
    preset: handheld_room
    seed: 103
    frames: 360
    render:
      photometric: *photo_mild
      trajectory:
        kind: scripted
        waypoints: [[-2.6, 0.0, -0.5], [-0.8, 0.2, 0.3], [1.0, -0.2, -0.3], [2.6, 0.0, 0.4]]
        start_yaw_deg: 90.0
        ramp_s: 0.6
        segments:
          - {duration: 2.0, speed_mps: 0.3}
          - {duration: 2.5, speed_mps: 0.5, yaw_rate_dps: 12.0}
          - {duration: 2.5, speed_mps: 0.5, yaw_rate_dps: -22.0, pitch_rate_dps: 4.0}
          - {duration: 2.5, speed_mps: 0.5, yaw_rate_dps: 14.0, pitch_rate_dps: -4.0}
          - {duration: 2.5, speed_mps: 0.4, yaw_rate_dps: -4.0}
  # rotation-dominant stretches: 45-50 deg/s at 5-6 cm/s between fast straight runs
  - name: p4-rotdominant
    preset: handheld_room
    seed: 104
    frames: 420
    render:
      photometric: *photo_hard
      trajectory:
        kind: scripted
        waypoints: [[-2.0, 0.1, -1.2], [2.0, -0.1, -1.2], [2.0, 0.1, 1.2], [-2.0, -0.1, 1.2]]
        closed: true
        start_yaw_deg: 30.0
        ramp_s: 0.6
        segments:
          - {duration: 1.5, speed_mps: 0.4}
          - {duration: 2.0, speed_mps: 0.8, yaw_rate_dps: 10.0}
          - {duration: 2.5, speed_mps: 0.06, yaw_rate_dps: 45.0}
          - {duration: 2.0, speed_mps: 0.9, yaw_rate_dps: -10.0}
          - {duration: 2.5, speed_mps: 0.05, yaw_rate_dps: -50.0, pitch_rate_dps: 8.0}
          - {duration: 3.5, speed_mps: 0.8, yaw_rate_dps: 5.0, pitch_rate_dps: -4.0}
  # a near wall (1.3 m) seen side-on while walking along it, swaying +-20 deg/s
  - name: p5-nearwall
    preset: handheld_room
    seed: 105
    frames: 360
    render:
      photometric: *photo_mild
      trajectory:
        kind: scripted
        waypoints: [[-2.6, 0.0, -1.7], [0.0, 0.15, -1.6], [2.6, 0.0, -1.7]]
        start_yaw_deg: 180.0
        ramp_s: 0.5
        segments:
          - {duration: 1.5, speed_mps: 0.3}
          - {duration: 1.5, speed_mps: 0.45, yaw_rate_dps: 20.0}
          - {duration: 1.5, speed_mps: 0.45, yaw_rate_dps: -20.0, pitch_rate_dps: 5.0}
          - {duration: 1.5, speed_mps: 0.4, yaw_rate_dps: -20.0}
          - {duration: 1.5, speed_mps: 0.45, yaw_rate_dps: 20.0, pitch_rate_dps: -5.0}
          - {duration: 1.5, speed_mps: 0.4, yaw_rate_dps: 15.0}
          - {duration: 1.5, speed_mps: 0.4, yaw_rate_dps: -15.0}
          - {duration: 1.5, speed_mps: 0.35}
  # a larger room, looking across it at walls 4-7 m away (case G's kind of view)
  - name: p6-farwall
    preset: handheld_room
    seed: 106
    frames: 450
    render:
      scene: {room_size: [12.0, 3.5, 9.0]}
      photometric: *photo_hard
      trajectory:
        kind: scripted
        waypoints: [[-1.5, 0.0, -1.0], [1.5, 0.2, -1.0], [1.5, 0.0, 1.0], [-1.5, -0.2, 1.0]]
        closed: true
        start_yaw_deg: 90.0
        ramp_s: 0.8
        segments:
          - {duration: 2.0, speed_mps: 0.4}
          - {duration: 3.0, speed_mps: 0.75, yaw_rate_dps: -12.0}
          - {duration: 2.5, speed_mps: 0.8, yaw_rate_dps: 25.0, pitch_rate_dps: 3.0}
          - {duration: 3.0, speed_mps: 0.75, yaw_rate_dps: -12.0, pitch_rate_dps: -3.0}
          - {duration: 4.5, speed_mps: 0.7, yaw_rate_dps: 8.0}
  # fast: 0.9 m/s mean, turns up to 55 deg/s (case F's kind of motion)
  - name: p7-fast
    preset: handheld_room
    seed: 107
    frames: 390
    render:
      photometric: *photo_mild
      trajectory:
        kind: scripted
        waypoints: [[-2.4, 0.1, -1.4], [2.4, -0.1, -1.4], [2.4, 0.1, 1.4], [-2.4, -0.1, 1.4]]
        closed: true
        start_yaw_deg: 45.0
        ramp_s: 0.5
        segments:
          - {duration: 2.0, speed_mps: 0.6}
          - {duration: 2.0, speed_mps: 1.0, yaw_rate_dps: 30.0}
          - {duration: 1.5, speed_mps: 1.1, yaw_rate_dps: -55.0}
          - {duration: 2.0, speed_mps: 0.9, yaw_rate_dps: 20.0, pitch_rate_dps: -10.0}
          - {duration: 1.5, speed_mps: 1.0, yaw_rate_dps: 55.0}
          - {duration: 2.0, speed_mps: 0.8, yaw_rate_dps: -25.0, pitch_rate_dps: 10.0}
          - {duration: 2.0, speed_mps: 0.9}
  # stop and go: twice nearly at a standstill (2-3 cm/s) while turning 25-30 deg/s
  - name: p8-stopgo
    preset: handheld_room
    seed: 108
    frames: 420
    render:
      photometric: *photo_hard
      trajectory:
        kind: scripted
        waypoints: *loop
        closed: true
        start_yaw_deg: 120.0
        ramp_s: 0.7
        segments:
          - {duration: 1.5, speed_mps: 0.35}
          - {duration: 2.0, speed_mps: 0.7, yaw_rate_dps: 8.0}
          - {duration: 2.0, speed_mps: 0.02, yaw_rate_dps: 25.0}
          - {duration: 2.0, speed_mps: 0.75, yaw_rate_dps: -8.0}
          - {duration: 2.0, speed_mps: 0.03, yaw_rate_dps: -30.0, pitch_rate_dps: 5.0}
          - {duration: 3.0, speed_mps: 0.8, pitch_rate_dps: -3.0}
          - {duration: 1.5, speed_mps: 0.5}
