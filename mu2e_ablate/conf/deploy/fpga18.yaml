# FPGA practice: 18-bit data and coefficient words (a DSP block's multiplier input), a 48-bit
# accumulator (its adder), round half up. docs/deployment.md has the formats and the costs.
data_bits: 18
coef_bits: 18
acc_bits: 48
input_frac_bits: 15     # x in [-4, 4) in steps of 2^-15
output_frac_bits: 16    # command in [-2, 2) before the clip to [-1, 1]
rounding: half_up
realisation: direct
headroom_bits: 1
range_spills: 8
word_bits: [10, 12, 14, 16, 18, 20, 24, 32]
realisations: [direct, coupled]
n_jobs: -1
hls_check: true         # export: MLP actors through hls4ml's C simulation (a g++ build each)
