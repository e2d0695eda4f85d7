camera: {focal_length: 152.0}
model: {y_convention: left}
p_field: {rows: 3, x_node: 92.0, y_node: 86.25}
