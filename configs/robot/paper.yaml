# Table 1 of the paper; the true plant equals the nominal model at t = 0.
name: paper
mass_scale: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
