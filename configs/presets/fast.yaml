# Preset `fast` (--preset fast): a quick look. Coarser DEM (cells twice the grid's: 10 mm for
# the usual 5 mm, whether the grid is the manifest's survey.dem or the default), no image-based sub-pixel refinement of the disparities, the
# left-right check at a quarter resolution, and fewer edge rays per dot. Orientation and
# targets keep their defaults (their cost is small); expect a noisier DEM.
# Print what a run would use: `lunapipe params SESSION --preset fast`.
detect_marks:
  rays_per_px: 0.5
  min_rays: 16
  max_rays: 64
build_dem:
  coarsen: 2
  refine_iterations: 0
  lr_scale: 4
