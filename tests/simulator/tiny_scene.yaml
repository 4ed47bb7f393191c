# A tiny scene for the determinism test (renders in a few seconds).
scene_format: simulator-scene/1
id: tiny
seed: 7
image: {width: 160, height: 160, bit_depth: 8, supersample: 1, row_chunk: 64}
cameras:
  nominal: {fx: 113.0, fy: 113.0, cx: 79.5, cy: 79.5}
  left_true: {fx_rel: {normal: [1.0, 0.006]}, dist: [{normal: [-0.05, 0.01]}, 0.0, 0.0, 0.0, 0.0]}
  right_true: {fx_rel: {normal: [1.0, 0.006]}, dist: [{normal: [-0.05, 0.01]}, 0.0, 0.0, 0.0, 0.0]}
rig: {center_oskm_mm: [-350.0, -150.0, 100.0], yaw_deg: 12.0, depression_deg: 48.0, baseline_mm: 200.0,
      convergence_deg: 5.0, right_rot_err_deg: {normal: [0.0, 0.2]}, baseline_err_mm: {normal: [0.0, 0.6]}}
test_object:
  boards:
    - name: floor
      origin_mm: [0, 0, 0]
      u_axis: [1, 0, 0]
      v_axis: [0, 1, 0]
      size_mm: [500, 500]
      dots: {pitch_mm: 50, first_mm: [25, 25], count: [10, 10], diameter_mm: 16}
      aruco: {dictionary: DICT_4X4_50, markers: [{id: 0, center_mm: [150, 150], size_mm: 30}]}
  positions:
    to_center: {origin_oskm_mm: [-84.0, 1105.0, -720.0], yaw_deg: -147.0}
  reference_position: to_center
manipulator:
  marks_pskm_mm:
    M1: {id: 40, center: [-100.0, 0.0, 62.0], normal: [0.0, -0.5, 0.8660254], up: [0.0, 0.8660254, 0.5]}
    M2: {id: 41, center: [100.0, 0.0, 62.0], normal: [0.0, -0.5, 0.8660254], up: [0.0, 0.8660254, 0.5]}
    M3: {id: 42, center: [0.0, -15.0, 140.0], normal: [0.0, -0.5, 0.8660254], up: [0.0, 0.8660254, 0.5]}
  gzu_center_pskm_mm: [0.0, 0.0, -220.0]
  gzu_top_pskm_mm: [0.0, 0.0, -160.0]
  limits: {az_deg: [-120.0, 120.0], r_mm: [250.0, 1100.0], h_mm: [-900.0, -100.0]}
  kinematic_error: {r_scale: {normal: [1.0, 0.002]}, dr_mm: {uniform: [-5.0, 5.0]}}
registration_poses:
  - {name: pose_01, az_deg: -30.0, r_mm: 600.0, h_mm: -560.0}
survey: {dem_x_mm: [-700.0, 400.0], dem_y_mm: [300.0, 1200.0], truth_cell_mm: 20.0, n_targets: 2, n_manual: 4, n_dem_targets: 1}
terrain: {fine_x_mm: [-1100.0, 700.0], fine_y_mm: [-150.0, 1500.0], fine_cell_mm: 10.0, coarse_cell_mm: 100.0,
          texture_cell_mm: 4.0, coarse_texture_cell_mm: 16.0, craters: 3, rocks: 5}
sun: {azimuth_deg: -150.0, elevation_deg: 40.0}
lazma: {window_center_oskm_mm: [-560.0, 260.0, -600.0], box_yaw_deg: -25.0}
