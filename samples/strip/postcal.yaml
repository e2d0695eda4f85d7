# A single strip, flat ground, 3 tie rows, 2 cm / 3 cm model noise.
camera:
  focal_length: 152.0
model:
  y_convention: left
  sd_xy: 0.02
  sd_z: 0.03
p_field:
  rows: 3
  x_node: 92.0
  y_node: 90.0
estimation:
  pairs: same-strip
