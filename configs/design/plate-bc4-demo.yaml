# Plate pre-analysis: a BC-4-like ballistic camera (configs/cameras/bc4-demo.yaml) at
# Zimmerwald, one plate of the demo series' kind. How well do the Hipparcos stars to a
# magnitude limit, over a usable part of the plate, measured to sigma, determine the
# camera constant, the principal point, the orientation and the distortion at degree 7?
# Run: python -m pipeline design configs/design/plate-bc4-demo.yaml --out out/design-plate
kind: plate
name: plate-bc4-demo
description: >-
  BC-4-like camera (c = 304.5 mm, 18 x 18 cm plates, R = 7 cm) at Zimmerwald, axis at
  azimuth 120 deg, altitude 60 deg; Hipparcos stars to Hp 9, comparator sigma 0.7 um.
camera: bc4-demo
epoch: "1976-03-01T22:00:00"       # mid-exposure, UTC
site: {lat_deg: 46.8772, lon_deg: 7.4652, height_m: 951.3}
weather: {pressure_hpa: 905.0, temperature_c: 5.0, humidity_pct: 70.0}
axis: {azimuth_deg: 120.0, altitude_deg: 60.0, swing_deg: 30.0}
parity: 1
degree: 7                           # A1, A3, A5 (the demo series' distortion)
nominal:                            # point of linearisation (defaults: camera c, 0, 0, no A)
  c_mm: 304.5
  A: [1.0e-2, -2.0e-5, 2.0e-8]
sigma_um: 0.7                       # per coordinate; or {ref_um, ref_mag, slope_um_per_mag, min_um}
mag_limit: 9.0                      # the camera's
usable_radius_mm: null              # the whole plate
completeness: 0.95                  # 5 % of the stars not measured (the demo's missing fraction)
angle_unit: arcsec
length_unit: um                     # c, x0, y0
variants:
  - {name: centre-only, usable_radius_mm: 60.0, description: "stars within 6 cm of the centre (R = 7 cm)"}
  - {name: bright, mag_limit: 7.5, sigma_um: 1.0, description: "a quick measurement of the bright stars"}
sweeps:
  mag_limit: [7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0]
  usable_radius_mm: [50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 127.3]
  sigma_um: [0.5, 0.7, 1.0, 1.5, 2.0, 3.0]
