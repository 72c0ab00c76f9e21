# P, I, D only (the "no Act" ablation)
name: pid
features: [P, I, D]
