# docs/method.md's K_max x gamma table: the step's largest peak / K_max over K_max x gamma,
# per plant and setpoint, for the paper's filter, the hold condition alone and the node's
# defaults (hold and rate-limit conditions). `make tables` runs it:
#   kecbf sweep config/sweeps/kmax_gamma.yaml --out runs/sweeps/kmax_gamma
base: {scenario: step, filter: agnostic, duration: 3.5}
grid:
  sim.plant: [panda, ideal]
  controller.setpoint_filter: [0.005, 1.0]
  k_max: [0.3, 0.5, 1.0, 2.0]
  gamma: [5.0, 10.0, 25.0, 50.0]
cases:
  - {label: "paper's filter", set: {filter.hold_condition: false, filter.rate_limit_condition: false}}
  - {label: hold condition, set: {filter.hold_condition: true, filter.rate_limit_condition: false}}
  - {label: defaults (+ rate limit)}
table: {rows: [sim.plant, controller.setpoint_filter], columns: label, value: peak_over_k_max, aggregate: max}
