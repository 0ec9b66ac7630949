# The 3-link arm of three_link.yaml with one sensor group: the joint encoders alone, for
# robustrack identify (docs/identify.md): what this sensor set can learn about the arm.
arm:
  links:
    - {mass_kg: 1.0, length_m: 0.5, com_m: 0.25, inertia_kgm2: 0.0208333}
    - {mass_kg: 0.8, length_m: 0.4, com_m: 0.2, inertia_kgm2: 0.0106667}
    - {mass_kg: 0.5, length_m: 0.25, com_m: 0.125, inertia_kgm2: 0.0026042}
  q0_rad: [-0.14, 2.41, -1.49]      # the pose at the path's start, to 3 mrad
  prior:
    q_rad: [-0.139, 2.413, -1.488]
    q_std_rad: [0.01, 0.01, 0.01]
    w_rad_s: [0.02, 0.03, 0.02]
    w_std_rad_s: [0.01, 0.01, 0.01]
    params:
      a1: {offset_pct: 10, std: 0.054}
      b2: {offset_pct: 10, std: 0.018}
      a2: {offset_pct: -10, std: 0.013}
      b3: {offset_pct: 10, std: 0.0025}
      a3: {offset_pct: -10, std: 0.001}
      L1: {offset_pct: -10, std: 0.05}
      L2: {offset_pct: 10, std: 0.04}
      L3: {offset_pct: -10, std: 0.025}
filter:
  # Without process noise on the rates the 14-state filter is overconfident here (mean NEES 58 against the
  # 95 % band 10.6-17.9 over 8 trials x 20 s); 1e-4 rad/s per step makes it consistent (14.8). docs/three_link.md.
  rate_noise_std_rad_s: 1.0e-4
reference:
  r0_m: 0.5
  r_amp_m: 0.12
  theta0_rad: 0.7854                # end-effector orientation theta = 45 deg ...
  theta_amp_rad: 0.2                # ... +- 0.2 rad
  theta_nu_rad_s: 0.05              # over a 126 s period
sensors:
  position: {enabled: false}
