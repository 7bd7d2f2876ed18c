# Efendić: control of the orientation elements of a terrestrial normal-case stereo pair
# (UMK 10/1318) by measured distances. 14 distances up to y_max = 30 m, variants A-G.
# Frame: camera 1 at the origin, camera 2 at (b, 0, 0); x along the base, y depth, z up; metres.
name: efendic-umk1318
description: >-
  Efendić (Geodetski list): 14 distances in the field of a normal stereo pair of the
  UMK 10/1318, variants A-G (reference A), unknowns db, dc_k2, dphi, domega, dchi.
b_m: 3.0
c_k_mm: 100.0
m_px_um: 10.0
weight_k: 813008.1300813008     # 10^6 / 1.23, as in the paper
m0: {distance: 3}               # the paper: m0 = mean error of distance no. 3 (p = 1.12 ~ 1)
unknowns: [db, dck, dphi, domega, dchi]
dphi_image: 2                   # 'dphi' is phi of the right image; phi_1 held (image 1 defines the frame)
height_differences: tilt_only   # (5a), (6a) as printed (-s dchi, s domega); 'full' = as (1c) gives them (shown beside)
weights: diagonal               # the paper's (5,t)-(7,t); 'points' = full covariance from the end points, model (8)
distance_forms: derived         # (5), (7) as derived; 'printed' reproduces the misprints (diagnostic)
undetermined: free              # null-space combinations left free (estimable variances)
translation_unit: mm
rotation_unit: cc
reference: A

distances:
  # parallel to x in the plane z = -2 m: s, x_M (mid_m), y
  - {id: 1, axis: x, s_m: 10, mid_m: 1.5, y_m: 12, z_m: -2}
  - {id: 2, axis: x, s_m: 20, mid_m: 1.5, y_m: 21, z_m: -2}
  - {id: 3, axis: x, s_m: 40, mid_m: 1.5, y_m: 30, z_m: -2}
  - {id: 4, axis: x, s_m: 20, mid_m: 11.5, y_m: 30, z_m: -2}
  - {id: 5, axis: x, s_m: 5, mid_m: 4.0, y_m: 12, z_m: -2}
  # parallel to y in the plane z = -2 m: s, y_M (mid_m; the printed head says x_M), x
  - {id: 6, axis: y, s_m: 12, mid_m: 24, x_m: -8.5, z_m: -2}
  - {id: 7, axis: y, s_m: 24, mid_m: 18, x_m: 1.5, z_m: -2}
  - {id: 8, axis: y, s_m: 18, mid_m: 21, x_m: 1.5, z_m: -2}
  - {id: 9, axis: y, s_m: 9, mid_m: 16.5, x_m: 1.5, z_m: -2}
  - {id: 10, axis: y, s_m: 6, mid_m: 9, x_m: 1.5, z_m: -2}
  - {id: 11, axis: y, s_m: 12, mid_m: 24, x_m: 11.5, z_m: -2}
  # parallel to z in the plane y = 30 m: s, z_M (mid_m), x
  - {id: 12, axis: z, s_m: 16, mid_m: 6, x_m: -18.5, y_m: 30}
  - {id: 13, axis: z, s_m: 16, mid_m: 6, x_m: 1.5, y_m: 30}
  - {id: 14, axis: z, s_m: 16, mid_m: 6, x_m: 21.5, y_m: 30}

points: []

# expected_equations: the paper's "Broj jednadžbi" (x and y distances give 2 equations, z gives 1)
variants:
  - {name: A, distances: [1, 2, 3, 6, 7, 10, 11, 12, 13, 14], expected_equations: 17}
  - {name: B, distances: [1, 3, 7, 10, 12, 13, 14], expected_equations: 11}
  - {name: C, distances: [4, 5, 8, 9, 13], expected_equations: 9}
  - {name: D, distances: [3, 4, 7, 8, 10], expected_equations: 10}
  # E-G: every distance on x = b/2 (db and dck not separable) and none parallel to x (no dchi):
  # the paper drops dck and dchi there and reports db, dphi, domega
  - {name: E, distances: [7, 8, 10], expected_equations: 6, drop: [dck, dchi]}
  - {name: F, distances: [7, 10], expected_equations: 4, drop: [dck, dchi]}
  - {name: G, distances: [7, 10, 13], expected_equations: 5, drop: [dck, dchi]}
