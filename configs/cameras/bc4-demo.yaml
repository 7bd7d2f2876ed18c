# A ballistic camera of the BC-4 kind: ~305 mm camera constant, 18 x 18 cm plates.
name: bc4-demo
c_mm: 304.5                 # nominal camera constant, mm
plate_size_mm: [180, 180]
R_cm: 7.0                   # zero radius of the decorrelated distortion, cm
max_degree: 9               # highest odd degree tried
wavelength_um: 0.45         # blue-sensitive emulsion
mag_limit: 9.5              # faintest stars used, blue emulsion: m = Hp + 0.8 (B-V) - 0.11
polarity: auto              # negative, positive or auto (decided from the scan)
position_sigma_um: 2.0      # a-priori std of a coordinate where the star list gives none
axis_uncertainty_deg: 3.0   # how far the approximate axis may be off
terms:
  decentering: false
  affinity: false
  symmetry_point: false
