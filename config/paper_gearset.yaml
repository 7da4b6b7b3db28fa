# The gear pair of Nikolic-Stanojevic, Dolicanin, Dimitrijevic (2010), Table 1.
# Given by the paper: 38/65 teeth, module 3 mm, 20 deg pressure angle, C4320 steel,
# P = 7.5 kW at n = 800 rpm on the pinion. Everything marked ASSUMPTION is NOT in the paper:
# it is gear_twin's own choice, stated here so that every result can be traced to it.
# Units: SI (m, kg, s, Pa, W); keys ending in _deg / _rpm are converted on load.
name: paper_gearset
pinion:
  teeth: 38
  module: 0.003
  pressure_angle_deg: 20.0
  face_width: 0.020             # ASSUMPTION: b = 20 mm (b/m = 6.7, b/d1 = 0.18)
  bore_radius: 0.015            # ASSUMPTION: 30 mm shaft seat (keyless, bore fixed as in the paper)
  profile_shift: 0.0            # ASSUMPTION: standard gear, x = 0
  addendum_coefficient: 1.0     # ASSUMPTION: ISO 53 profile A basic rack, h_aP = 1.0 m
  dedendum_coefficient: 1.25    # ASSUMPTION: h_fP = 1.25 m
  root_fillet_coefficient: 0.38 # ASSUMPTION: rack tip radius rho_fP = 0.38 m
  extra_inertia: 0.0            # the paper's J are those of the gears alone
  # ASSUMPTION: design-load tip relief (not in the paper). C_a = 3.5 um on both gears, linear,
  # long relief (from the single-contact point to the tip): the C_a that minimises the loaded
  # static transmission error at the rated torque (tooth_contact.relief_chart in 0.1 um steps,
  # coarse FE basis, load-dependent flank contact: LSTE p-p 0.29 um against 1.72 um
  # unmodified; it was 2.5 um with the former load-independent Hertz term, a stiffer pair).
  # Smaller than ISO's rule of thumb F_bn / (b c') = 6.3 um: 2.4e-9 of the 4.0e-9 m/N mean mesh
  # compliance (unmodified, rated load) is the twist of the solid blanks, common to all teeth,
  # which needs no relief.
  profile_modification:
    tip_relief: 3.5e-6
    shape: linear
  quality:
    grade: 6                    # ASSUMPTION: ISO 1328-1 grade 6 (the K_v rating uses the same)
    pattern: none               # none | worst | random (seeded): deviations in the LTCA
wheel:
  teeth: 65
  module: 0.003
  pressure_angle_deg: 20.0
  face_width: 0.020             # ASSUMPTION: same face width as the pinion
  bore_radius: 0.020            # ASSUMPTION: 40 mm shaft seat
  profile_shift: 0.0
  addendum_coefficient: 1.0
  dedendum_coefficient: 1.25
  root_fillet_coefficient: 0.38
  extra_inertia: 0.0
  profile_modification:         # ASSUMPTION: the same design-load tip relief as the pinion
    tip_relief: 3.5e-6
    shape: linear
  quality:
    grade: 6
    pattern: none
  # ASSUMPTION: solid blanks (no web), as the paper's Fig. 2 mesh suggests.
material:
  name: C4320 (case-hardening steel, ~20MnCr5)
  youngs_modulus: 210.0e9
  poisson_ratio: 0.3
  density: 7850.0
  sigma_h_lim: 1500.0e6         # ASSUMPTION: ISO 6336-5 case-carburised, quality MQ
  sigma_f_lim: 500.0e6          # ASSUMPTION: ISO 6336-5 case-carburised, quality MQ
centre_distance: null           # from the profile shifts: 154.5 mm for x1 = x2 = 0
damping:
  mesh_damping_ratio: 0.05      # ASSUMPTION: typical 0.03-0.10 for a lubricated steel mesh
  modal_damping_ratio: 0.02     # ASSUMPTION: FE body modes
model:
  internal_rate: 50000.0        # Hz
  # ltca: loaded tooth contact (pair stiffness + separation with the tip relief above); square_wave
  # (ISO 6336-1 c_gamma with 1.75x jumps), tabulated (FE curve), constant (the paper's eq. 18 exactly)
  stiffness_model: ltca
  # ASSUMPTION: normal backlash j_bn = 0.15 mm, the AGMA 2002 minimum
  # (2/3)(0.06 + 0.0005 a + 0.03 m) mm = 0.151 mm for a = 154.5 mm, m = 3 mm (the paper gives none).
  backlash: 0.15e-3             # m along the line of action; > 0 enables contact loss
  transmission_error: []        # m per mesh harmonic; empty: no STE excitation
  n_modes: 20
rating:
  power: 7500.0                 # W, the paper's operating point
  speed_rpm: 800.0              # pinion speed
  application_factor: 1.0
  max_torque_factor: 5.0
  max_speed_factor: 10.0        # speed sweeps up to 8000 rpm pass the mesh resonance
  required_life_cycles: 1.0e10
