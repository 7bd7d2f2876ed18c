# A small camera for fast tests: 60 x 60 mm plate, c = 100 mm (field still ~33 degrees).
name: test-small
c_mm: 100.0                 # nominal camera constant, mm
plate_size_mm: [60, 60]
R_cm: 2.5                   # distortion zero radius, cm (plate corner at 4.24 cm)
max_degree: 7
wavelength_um: 0.45
mag_limit: 7.5              # blue-emulsion magnitude (Hp + 0.8 (B-V) - 0.11): ~350 stars
polarity: auto
position_sigma_um: 2.0
axis_uncertainty_deg: 3.0
terms:
  decentering: false
  affinity: false
  symmetry_point: false
