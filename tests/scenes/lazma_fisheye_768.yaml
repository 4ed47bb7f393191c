# LAZMA variant (768 px, issue 21 σ): a strong wide-angle lens (fx 340 px at 768², a 97° field; k1 ≈ -0.30, k2 ≈ 0.08), a 130 × 110 mm GZU with plain faces and three painted stripes; 8-bit; control offset +2.5° az, -6 mm r (about 28 mm, mostly across the radius).
# Made from tests/scenes/gzu_checker_768.yaml for the LAZMA σ tests (tests/stages/test_lazma_sigma.py). Schema: simulator/README.md
scene_format: simulator-scene/1
id: lazma_fisheye_768
description: 'LAZMA variant (768 px, issue 21 σ): a strong wide-angle lens (fx 340 px at 768², a 97° field; k1 ≈ -0.30, k2
  ≈ 0.08), a 130 × 110 mm GZU with plain faces and three painted stripes; 8-bit; control offset +2.5° az, -6 mm r (about 28
  mm, mostly across the radius).'
seed: 12
image:
  width: 768
  height: 768
  bit_depth: 8
  supersample: 2
  row_chunk: 128
  adaptive: true
  edge_contrast: 0.2
cameras:
  nominal:
    fx: 340.0
    fy: 340.0
    cx: 383.5
    cy: 383.5
  left_true:
    fx_rel:
      normal:
      - 1.0
      - 0.006
    dcx_px:
      normal:
      - 0.0
      - 1.5
    dcy_px:
      normal:
      - 0.0
      - 1.5
    dist:
    - normal:
      - -0.3
      - 0.01
    - normal:
      - 0.08
      - 0.01
    - normal:
      - 0.0
      - 0.0004
    - normal:
      - 0.0
      - 0.0004
    - 0.0
  right_true:
    fx_rel:
      normal:
      - 1.0
      - 0.006
    dcx_px:
      normal:
      - 0.0
      - 1.5
    dcy_px:
      normal:
      - 0.0
      - 1.5
    dist:
    - normal:
      - -0.3
      - 0.01
    - normal:
      - 0.08
      - 0.01
    - normal:
      - 0.0
      - 0.0004
    - normal:
      - 0.0
      - 0.0004
    - 0.0
rig:
  center_oskm_mm:
  - -350.0
  - -150.0
  - 100.0
  yaw_deg: 12.0
  depression_deg: 48.0
  baseline_mm: 200.0
  convergence_deg: 5.0
  left_rot_err_deg:
    normal:
    - 0.0
    - 0.15
  right_rot_err_deg:
    normal:
    - 0.0
    - 0.15
  baseline_err_mm:
    normal:
    - 0.0
    - 0.8
test_object:
  thickness_mm: 8.0
  boards:
  - name: floor
    origin_mm:
    - 0
    - 0
    - 0
    u_axis:
    - 1
    - 0
    - 0
    v_axis:
    - 0
    - 1
    - 0
    size_mm:
    - 500
    - 500
    dots:
      pitch_mm: 50
      first_mm:
      - 25
      - 25
      count:
      - 10
      - 10
      diameter_mm: 16
    aruco:
      dictionary: DICT_4X4_50
      markers:
      - id: 0
        center_mm:
        - 150
        - 150
        size_mm: 30
        rotation_deg: 0
      - id: 1
        center_mm:
        - 400
        - 150
        size_mm: 30
        rotation_deg: 0
      - id: 2
        center_mm:
        - 150
        - 400
        size_mm: 30
        rotation_deg: 90
  - name: back
    origin_mm:
    - 500
    - 0
    - 0
    u_axis:
    - -1
    - 0
    - 0
    v_axis:
    - 0
    - 0
    - 1
    size_mm:
    - 500
    - 450
    dots:
      pitch_mm: 50
      first_mm:
      - 25
      - 25
      count:
      - 10
      - 9
      diameter_mm: 16
    aruco:
      dictionary: DICT_4X4_50
      markers:
      - id: 3
        center_mm:
        - 100
        - 100
        size_mm: 30
        rotation_deg: 0
      - id: 4
        center_mm:
        - 400
        - 150
        size_mm: 30
        rotation_deg: 0
      - id: 5
        center_mm:
        - 200
        - 350
        size_mm: 30
        rotation_deg: 0
  - name: side
    origin_mm:
    - 0
    - 0
    - 0
    u_axis:
    - 0
    - 1
    - 0
    v_axis:
    - 0
    - 0
    - 1
    size_mm:
    - 500
    - 450
    dots:
      pitch_mm: 50
      first_mm:
      - 25
      - 25
      count:
      - 10
      - 9
      diameter_mm: 16
    aruco:
      dictionary: DICT_4X4_50
      markers:
      - id: 6
        center_mm:
        - 150
        - 100
        size_mm: 30
        rotation_deg: 0
      - id: 7
        center_mm:
        - 350
        - 250
        size_mm: 30
        rotation_deg: 0
      - id: 8
        center_mm:
        - 100
        - 350
        size_mm: 30
        rotation_deg: 0
  positions:
    to_left:
      origin_oskm_mm:
      - -322.0
      - 1144.0
      - -720.0
      yaw_deg: -132.0
      pitch_deg: 1.15
      roll_deg: -1.15
    to_center:
      origin_oskm_mm:
      - -84.0
      - 1105.0
      - -720.0
      yaw_deg: -147.0
      pitch_deg: 1.15
      roll_deg: -1.15
    to_right:
      origin_oskm_mm:
      - 150.0
      - 1044.0
      - -720.0
      yaw_deg: -162.0
      pitch_deg: 1.15
      roll_deg: -1.15
  reference_position: to_center
manipulator:
  dictionary: DICT_4X4_50
  marks_pskm_mm:
    M1:
      id: 40
      center:
      - -100.0
      - 0.0
      - 62.0
      normal:
      - 0.0
      - -0.5
      - 0.8660254
      up:
      - 0.0
      - 0.8660254
      - 0.5
      size_mm: 36
    M2:
      id: 41
      center:
      - 100.0
      - 0.0
      - 62.0
      normal:
      - 0.0
      - -0.5
      - 0.8660254
      up:
      - 0.0
      - 0.8660254
      - 0.5
      size_mm: 36
    M3:
      id: 42
      center:
      - 0.0
      - -15.0
      - 140.0
      normal:
      - 0.0
      - -0.5
      - 0.8660254
      up:
      - 0.0
      - 0.8660254
      - 0.5
      size_mm: 36
  gzu_center_pskm_mm:
  - 0.0
  - 0.0
  - -220.0
  gzu_top_pskm_mm:
  - 0.0
  - 0.0
  - -160.0
  gzu_size_mm:
  - 130.0
  - 110.0
  limits:
    az_deg:
    - -120.0
    - 120.0
    r_mm:
    - 250.0
    - 1100.0
    h_mm:
    - -900.0
    - -100.0
  kinematic_error:
    r_scale:
      normal:
      - 1.0
      - 0.002
    dr_mm:
      uniform:
      - -5.0
      - 5.0
  gzu_pattern: stripes
registration_poses:
- name: pose_01
  az_deg: -30.0
  r_mm: 600.0
  h_mm: -560.0
- name: pose_02
  az_deg: -8.0
  r_mm: 900.0
  h_mm: -700.0
- name: pose_03
  az_deg: 12.0
  r_mm: 520.0
  h_mm: -600.0
- name: pose_04
  az_deg: -42.0
  r_mm: 800.0
  h_mm: -650.0
- name: pose_05
  az_deg: 18.0
  r_mm: 760.0
  h_mm: -520.0
- name: pose_06
  az_deg: -22.0
  r_mm: 1000.0
  h_mm: -620.0
survey:
  dem_x_mm:
  - -700.0
  - 400.0
  dem_y_mm:
  - 300.0
  - 1200.0
  dem_cell_mm: 5.0
  truth_cell_mm: 2.0
  n_targets: 5
  n_manual: 40
  n_dem_targets: 3
  pick_noise_px: 0.3
terrain:
  base_z_mm: -800.0
  fine_x_mm:
  - -1100.0
  - 700.0
  fine_y_mm:
  - -150.0
  - 1500.0
  fine_cell_mm: 3.0
  coarse_cell_mm: 40.0
  texture_cell_mm: 1.0
  coarse_texture_cell_mm: 4.0
  craters: 12
  rocks: 40
sun:
  azimuth_deg: -150.0
  elevation_deg: 62.0
  irradiance: 1.0
  ambient: 0.15
lazma:
  window_center_oskm_mm:
  - -560.0
  - 260.0
  - -600.0
  box_size_mm:
  - 220.0
  - 160.0
  box_yaw_deg: -25.0
  window_radius_mm: 30.0
  clearance_mm: 40.0
  control_daz_deg: 2.5
  control_dr_mm: -6.0
effects:
  psf_sigma_px: 1.0
  full_well_e: 12000.0
  read_noise_e: 10.0
  vignetting: 0.2
  exposure: 1.0
requirements:
  target_error_mm: 15.0
  lazma_error_mm: 4.0
