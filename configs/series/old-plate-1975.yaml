# A scan of an old plate like the 1975 one of the detection work (docs/detect.md, "Saturated discs"):
# 8-bit, 3000 x 3000 px of 20 um, the catalogue's stars saturated discs 30-70 px across
# (exponential photographic halos: the disc grows ~9 px per magnitude), scanner noise on the
# clipped discs, an unexposed margin of 1 mm around the 58 mm format, dust and a hair.
name: old-plate-1975
seed: 1975
camera: test-small
catalog: hipparcos
epochs:
  start: "1975-01-01"
  end: "1975-12-31"
  local_hours: [20.0, 27.0]
image:
  pixel_size_um: 20.0
  polarity: negative
  fwhm_px: [2.5, 6.0]         # Gaussian core at mag_limit and at bright_mag
  bright_mag: 3.0
  faint_density: 0.3
  fog_density: [0.4, 0.05]
  density_limit: 2.0          # 1 % transmission: 2-3 counts of 250
  grain_density: 0.012
  max_counts: 250             # 8-bit scan
  bits: 8
  read_noise_counts: 1.0      # the only noise on a clipped disc: bumps of +-1 count
  halo_density: 20.0          # wing at the camera's mag_limit (7.5); disc diameter 2 halo_scale ln(wing / (limit - fog))
  halo_scale_px: 5.0
  margin_mm: 1.0
  margin_density: 0.05
  dust: 12
  hairs: 1
plates:
  - {name: old-001, kind: image}
