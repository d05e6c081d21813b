# !!! WARNING: PLAIN AND OPEN.  The base's router listens on every interface with no TLS, no authentication and
# !!! no access control (see deploy/fleet/secure/ for the secure fleet).
# The fleet's base station: a router the robots' routers join, and the base service, which stores each robot's
# events once and acknowledges them.  Its operator sees the whole fleet:
#   ivm up -c deploy/fleet/base.yaml
#   ivm watch --fleet -e tcp/127.0.0.1:7447              # every robot's events, with a robot column
#   ivm web -e tcp/127.0.0.1:7447 --robot base           # GET /api/events?robot=rover1
#   ivm memory state -e tcp/127.0.0.1:7447 --robot rover1 # any robot's memory, through its router
robot: base
router: [tcp/0.0.0.0:7447]
hub: null
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  listen: []
  lease_ms: 3000
  reconnect_ms: 500
fleet:
  base: base
  store_dir: /var/lib/ivm/fleet    # <robot>/events.jsonl and <robot>/<seq>.jpg
services: [base]
