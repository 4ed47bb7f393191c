# The declarative pipeline: artifacts (paths under out/) and stages (module, inputs,
# outputs, parameters). Inputs named `session:<path>` are files or folders of the
# session itself (hashed for the cache key); the manifest is always an input.
# An input ending in `?` is optional (quote it). Inputs named `run:<file>` are the
# engine's own files under out/ (metrics/, evaluation.json) or this run's live state
# (state.json, not part of the cache key); they are optional. An artifact path ending in `/` is a folder.
# `verdicts:` names the QA verdicts a stage issues (metrics.json has `verdict.<name>`, `unknown`
# until the stage has run); the one stage with `final: true` runs last, also after a failure.
# Stages that do not depend on each other run side by side (LUNAPIPE_WORKERS at once); one with
# `alone: true` runs with no other stage beside it.
version: 1

artifacts:
  marks:            marks/
  marks_overlays:   overlays/marks/
  detections:       detections.json
  orientation:      orientation.json
  orient_residuals: orientation_residuals.csv
  colmap:           colmap/
  stereo_opencv:    stereo_opencv.yaml
  registration:     registration.json
  dem:              dem/dem.tif
  dem_meta:         dem/dem.json
  dem_sigma:        dem/dem_sigma.tif
  dem_flags:        dem/dem_flags.tif
  mesh:             dem/mesh.ply
  ortho:            dem/ortho.png
  ortho_world:      dem/ortho.pgw
  manual_dem:       dem/manual_dem.tif
  dem_compare:      dem/compare.json
  dem_diff:         dem/diff.tif
  targets:          targets.json
  placement_map:    dem/placement_3sigma.tif
  lazma:            lazma.json
  report:           report.html

stages:
  detect_marks:
    module: stages.detect_marks
    inputs: [session:calibration, session:registration]
    outputs: [marks, marks_overlays, detections]
    params: {}

  orient:
    module: stages.orient
    inputs: [marks, detections]
    outputs: [orientation, orient_residuals, colmap, stereo_opencv]
    params: {}

  register_arm:
    module: stages.register_arm
    inputs: [marks, detections, orientation]
    outputs: [registration]
    params: {}

  build_dem:
    module: stages.build_dem
    inputs: [session:survey/left.png, session:survey/right.png, session:survey/picks.csv, orientation, registration]
    outputs: [dem, dem_meta, dem_sigma, dem_flags, mesh, ortho, ortho_world]
    alone: false      # beside align_lazma: 1.06 GB peak at 2048², 14.3 s for 17.1 s alone (BENCHMARKS.md, session 10)
    params: {}

  build_manual_dem:
    module: stages.build_manual_dem
    inputs: [session:survey, orientation, registration, dem, dem_meta]
    outputs: [manual_dem, dem_compare, dem_diff]
    params: {}

  compute_targets:
    module: stages.compute_targets
    inputs: [session:survey, orientation, registration, "dem?", "dem_meta?", "dem_sigma?"]
    outputs: [targets]
    verdicts: [target]
    params: {}

  map_placement:
    module: stages.map_placement
    inputs: [orientation, registration, dem, dem_meta, "dem_sigma?"]     # not targets: beside compute_targets
    outputs: [placement_map]
    params: {}

  align_lazma:
    module: stages.align_lazma
    inputs: [session:lazma, "session:survey/left.png", "session:registration?", orientation, registration]
    outputs: [lazma]
    verdicts: [lazma]
    params: {}

  render_report:
    module: stages.render_report
    inputs: ["detections?", "marks_overlays?", "orientation?", "orient_residuals?", "registration?",
             "dem?", "dem_meta?", "dem_sigma?", "dem_flags?", "ortho?", "manual_dem?", "dem_compare?", "dem_diff?",
             "targets?", "placement_map?", "lazma?", "session:survey/left.png", "session:lazma",
             "run:metrics/", "run:evaluation.json", "run:state.json"]
    outputs: [report]
    final: true
    params: {}
