# Tiny run of the whole pipeline, for CI, the tests and quick checks of any sequence folder:
# the first 12 frames at 160 x 112 px (flow and pose at 40 x 28), 2 imperative iterations.
data:
  format: auto
  image_width_px: 160
  image_height_px: 112
  max_frames: 12
backend:
  max_iterations: 20
learning:
  iterations: 2
