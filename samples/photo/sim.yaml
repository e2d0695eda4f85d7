# postcal simulate settings for the demo loop (make demo-loop); every key is optional.
flight:
  strips: 4
  photos: 16
  focal_length: 152.0       # mm
  height: 1520.0            # m above the mean terrain (1:10,000)
  azimuth: 35.0             # degrees
  alternate: true
  attitude_sd: 1.0          # gon
  position_sd: 5.0          # m
points:
  rows: 3
  relief: 30.0              # m
  control: perimeter
errors:
  noise: 3.0                # um
  p:                        # x errors at the 9 positions of Fig. 1, um: rows top/middle/bottom, columns s/m/d
    - [6.0, 0.0, 10.0]
    - [-4.0, 0.0, -6.0]
    - [6.0, 0.0, 10.0]
formation:
  y_convention: left
  ro_bias: [300.0, -200.0, 150.0, 250.0, -180.0]   # urad: phi1, kappa1, phi2, omega2, kappa2
seed: 1
