# A fast series for tests: the 60 mm test camera, 3 star lists and 1 small scan (2400 x 2400 px).
name: test-small
seed: 4242
camera: test-small
catalog: hipparcos
site:
  name: Zimmerwald
  lat_deg: 46.8772
  lon_deg: 7.4652
  elevation_m: 951.3
epochs:
  start: "1975-01-01"
  end: "1977-12-31"
  local_hours: [20.0, 27.0]
weather:
  pressure_hpa: [905.0, 6.0]
  temperature_c: [7.0, 7.0]
  humidity_pct: [70.0, 15.0]
axis:
  az_deg: [0.0, 360.0]
  alt_deg: [45.0, 85.0]
  swing_deg: [0.0, 360.0]
  parity: [1, -1]
  approx_error_deg: 1.0
camera_constant:
  temp_coeff_um_per_c: 2.0
  ref_temperature_c: 10.0
  std_um: 8.0
principal_point:
  std_um: 20.0
distortion:
  A: [0.2, -6.0e-3]               # um/cm^3, um/cm^5 (R = 2.5 cm): ~5 um at the plate corner, A3 well determined
  plate_std: [5.0e-3, 1.0e-4]
starlist:
  noise_um: 1.5
  missing_fraction: 0.05
  spurious_fraction: 0.03
  outlier_fraction: 0.01
  outlier_um: [15.0, 60.0]
image:
  pixel_size_um: 25.0
  polarity: negative
  dust: 6
  hairs: 1
plates:
  - {name: ts-001, kind: starlist, parity: 1}
  - {name: ts-002, kind: starlist, parity: -1}
  - {name: ts-003, kind: starlist}
  - {name: ts-004, kind: image}
