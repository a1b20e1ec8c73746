# franka_sim as the simulated stack runs it (kecbf run): every parameter at the node's
# default (docs/nodes.md); a value set here overrides it for every run (`kecbf run --set
# sim.NAME=VALUE` for one run).
franka_sim:
  ros__parameters: {}
