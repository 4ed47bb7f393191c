# Preset `careful` (--preset careful): the slow, most accurate settings. Twice the edge rays
# per dot at a finer sampling step, the left-right check at full resolution, one more
# Gauss-Newton pass of the disparity refinement.
# Print what a run would use: `lunapipe params SESSION --preset careful`.
detect_marks:
  rays_per_px: 2.0
  max_rays: 256
  sample_step_px: 0.125
build_dem:
  lr_scale: 1
  refine_iterations: 3
