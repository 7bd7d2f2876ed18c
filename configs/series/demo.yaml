# The demo series: a BC-4-like ballistic camera at a European satellite-triangulation
# station (Zimmerwald, approximate coordinates), 1973-1979; 6 comparator star lists and
# 2 scanned plates. The distortion is systematic (degree 7, ~10 um near the plate corner)
# with small plate-to-plate variations. See pipeline/simulate/config.py for every key.
name: demo
seed: 19730415
camera: bc4-demo
catalog: hipparcos
site:
  name: Zimmerwald
  lat_deg: 46.8772
  lon_deg: 7.4652
  elevation_m: 951.3
epochs:
  start: "1973-03-01"
  end: "1979-10-31"
  local_hours: [20.0, 27.5]       # local mean solar time, 20:00 to 03:30
weather:
  pressure_hpa: [905.0, 6.0]      # mean, std
  temperature_c: [7.0, 7.0]
  humidity_pct: [70.0, 15.0]
axis:
  az_deg: [0.0, 360.0]
  alt_deg: [40.0, 90.0]
  swing_deg: [0.0, 360.0]
  parity: [1, -1]
  approx_error_deg: 1.0
camera_constant:                  # follows temperature, plus a random part
  temp_coeff_um_per_c: 2.0
  ref_temperature_c: 10.0
  std_um: 8.0
principal_point:
  std_um: 20.0
distortion:
  A: [1.0e-2, -2.0e-5, 2.0e-8]    # um/cm^3, um/cm^5, um/cm^7 (R = 7 cm from the camera)
  plate_std: [3.0e-4, 1.0e-6, 0.0]
exptime_s: 4.0
starlist:
  noise_um: 1.5                  # per coordinate, a real comparator (docs/spec-notes.md, item 3)
  noise_slope_um_per_mag: 0.0
  noise_ref_mag: 6.0
  missing_fraction: 0.05
  spurious_fraction: 0.03
  outlier_fraction: 0.01
  outlier_um: [15.0, 60.0]
image:
  pixel_size_um: 25.0             # 7200 x 7200 px on the 180 mm plate
  polarity: negative
  fwhm_px: [2.0, 4.0]
  bright_mag: 2.0
  faint_density: 0.3
  fog_density: [0.35, 0.12]
  density_limit: 2.2
  grain_density: 0.012
  max_counts: 60000.0
  dust: 12
  hairs: 1
plates:
  - {name: demo-001, kind: starlist}
  - {name: demo-002, kind: starlist}
  - {name: demo-003, kind: starlist}
  - {name: demo-004, kind: starlist}
  - {name: demo-005, kind: starlist}
  - {name: demo-006, kind: starlist}
  - {name: demo-007, kind: image}
  - {name: demo-008, kind: image}
