# Tiny run of the whole pipeline, for CI and the tests: few small frames, few iterations.
data:
  format: euroc
  image_width_px: 160
  image_height_px: 112
  max_frames: 12
backend:
  max_iterations: 20
learning:
  iterations: 2
