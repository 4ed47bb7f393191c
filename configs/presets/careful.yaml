# Preset `careful` (--preset careful): the slower, most accurate DEM settings measured on
# bench_small (true geometry, scored against truth): the left-right check at full resolution
# and 5x5 matching blocks: DEM RMSE 1.53 mm against 1.57 mm with the defaults, the same
# completeness (0.90). More refinement passes were tried and are worse (3: 1.67 mm, 4: 1.76 mm).
# Print what a run would use: `lunapipe params SESSION --preset careful`.
build_dem:
  lr_scale: 1
  block_size: 5
