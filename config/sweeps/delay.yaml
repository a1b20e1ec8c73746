# docs/method.md's delay table: the step's peak links' energy [J] (gamma 10, K_max 1 J) with
# the command of step k applied from step k + d, for the paper's filter and for the node's
# defaults with command_delay 0 to 7 ms. `make tables` runs it:
#   kecbf sweep config/sweeps/delay.yaml --out runs/sweeps/delay
base: {scenario: step, filter: agnostic, gamma: 10.0, k_max: 1.0, duration: 2.5}
grid:
  sim.plant: [ideal, panda]
  sim.command_delay_steps: [0, 1, 2, 5]
cases:
  - {label: "paper's filter", set: {filter.hold_condition: false, filter.rate_limit_condition: false}}
  - {label: command_delay 0, set: {filter.command_delay: 0.0}}
  - {label: 1 ms, set: {filter.command_delay: 0.001}}
  - {label: 2 ms, set: {filter.command_delay: 0.002}}
  - {label: 5 ms, set: {filter.command_delay: 0.005}}
  - {label: 7 ms, set: {filter.command_delay: 0.007}}
table: {rows: [sim.plant, sim.command_delay_steps], columns: label, value: max_kinetic_energy}
