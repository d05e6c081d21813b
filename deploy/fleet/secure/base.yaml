# A secure fleet's base station: its router takes only TLS clients and routers of the fleet's CA, and its access
# control (shared/security.py, fleet_access) lets each robot's router send only under its own robot key.
#   ivm certs /etc/ivm/certs --base base=base.local --robot rover1 --robot rover2
#   (on a workstation; the base gets ca.pem and the base.* folders, robot R ca.pem and the R.* folders; never
#   ca.key. Each robot's and the base's identities are their own: base.router, base.base, base.operator, ...)
#   IVM_CERTS=/etc/ivm/certs ivm up -c deploy/fleet/secure/base.yaml
#   IVM_CERTS=... ivm memory reset -c deploy/fleet/secure/base.yaml --robot rover2 --identity base.operator
robot: base
router: [tls/0.0.0.0:7447]
hub: null
zenoh:
  mode: client
  connect: [tls/127.0.0.1:7447]
  listen: []
  lease_ms: 3000
  reconnect_ms: 500
fleet:
  base: base
  store_dir: /var/lib/ivm/fleet
security:
  certs: null                      # $IVM_CERTS
  robot: base                      # the base's own identities: base.router, base.base, base.operator, base.viewer
  boards: {}
  fleet_robots: [rover1, rover2]   # robot R's router (identity R.router) sends only under ivm/R/
  operators: [base.operator]       # may query every robot's memory and scorer (reset, rates, snapshot, merge)
  viewers: [base.viewer]           # may watch the fleet's events (ivm watch --fleet)
services: [base]
