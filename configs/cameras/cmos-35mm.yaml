# A small CMOS camera behind a 35 mm lens: 1024 x 768 px of 6.9 um (2 x 2 binned), 11.4 x 8.6 deg.
# No mag_limit: the depth of a frame depends on the night and the exposure; blind identification
# finds it (docs/identify.md). Give mag_limit only as a hint if the depth is known.
name: cmos-35mm
c_mm: 35.3                  # focal length from the lens's data sheet, mm (the adjustment refines it)
plate_size_mm: [7.0656, 5.2992]   # sensor size: 1024 x 6.9 um, 768 x 6.9 um
R_cm: 0.3                   # distortion zero radius, cm (~0.7 of the half-diagonal, 0.44 cm)
max_degree: 5
wavelength_um: 0.55         # unfiltered CMOS: effective wavelength for refraction
polarity: positive          # stars bright on a dark sky
emulsion:                   # the sensor's magnitude from Hp and B-V: m = Hp (about V for a broad band)
  colour_coeff: 0.0
  zero_mag: 0.0
  bv_default: 0.6
axis_uncertainty_deg: 3.0
