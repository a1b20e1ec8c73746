"""``python -m kecbf_ros.bringup.bench relay|floor ROLE [--clock]``: the bench's peer
processes."""

import sys

from kecbf_ros.bringup.bench.probes import floor_role_main, relay_main

if sys.argv[1:2] == ["relay"]:
    relay_main()
elif sys.argv[1:2] == ["floor"]:
    floor_role_main(sys.argv[2] if len(sys.argv) > 2 else "", "--clock" in sys.argv[3:])
else:
    sys.exit("usage: python -m kecbf_ros.bringup.bench relay | floor ROLE [--clock]")
