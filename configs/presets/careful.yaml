# Preset `careful` (--preset careful): the slower, most accurate DEM settings measured on
# bench_small (true geometry, scored against truth): the left-right check at full resolution
# and 5x5 matching blocks: DEM RMSE 1.56 mm against 1.62 mm with the defaults, completeness
# 0.971 against 0.967. More refinement passes were tried and were worse (3: +0.1 mm, 4: +0.2 mm).
# Print what a run would use: `lunapipe params SESSION --preset careful`.
build_dem:
  lr_scale: 1
  block_size: 5
