# A secure fleet's base station: its router takes only TLS clients and routers of the fleet's CA, and its access
# control (shared/security.py, fleet_access) lets each robot's router send only under its own robot key.
#   ivm certs /etc/ivm/certs --fleet-router rover1 --fleet-router rover2 --board uplink --board base --host base.local
#   (on a workstation; each robot gets ca.pem and its own NAME.pem/NAME.key, plus uplink's; never ca.key)
#   IVM_CERTS=/etc/ivm/certs ivm up -c deploy/fleet/secure/base.yaml
#   IVM_CERTS=... ivm memory reset -c deploy/fleet/secure/base.yaml --robot rover2 --identity operator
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
  identities: {router: router, base: base, up: viewer, client: viewer}
  boards: {}
  fleet_robots: [rover1, rover2]   # each robot's router identity is its name: it sends only under ivm/<name>/
  operators: [operator]            # may query every robot's memory and scorer (reset, rates, snapshot, merge)
  viewers: [viewer]                # may watch the fleet's events (ivm watch --fleet)
services: [base]
