# impedance_controller as the simulated stack runs it (kecbf run): every parameter at the
# node's default, the paper's gains (docs/nodes.md); a value set here overrides it for
# every run (`kecbf run --set controller.NAME=VALUE` for one run).
impedance_controller:
  ros__parameters: {}
