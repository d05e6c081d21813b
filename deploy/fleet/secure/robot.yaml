# A secure fleet robot's main board: its router (identity rover1.router) joins the base's router over TLS; the
# base's router (identity base.router) may forward to it only what the base's access control let through. Every
# identity here is this robot's own (security.robot: rover1.memory, rover1.operator, ...): no other robot's
# certificate is granted anything by this robot's router.
#   IVM_CERTS=/etc/ivm/certs ivm up -c deploy/fleet/secure/robot.yaml       (rover1; for rover2 change the
#   two names below: robot and security.robot)
robot: rover1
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
  connect: [tls/base.local:7447]   # the base's router (its certificate names base.local: --base base=base.local)
  uplink_kbps: 256
  queue_dir: /var/lib/ivm/uplink
security:
  certs: null                      # $IVM_CERTS
  robot: rover1                    # its identities: rover1.router, .memory, .scorer, .encoder, .uplink, .operator, .viewer
  fleet_base: base.router          # the base's router: what the base's operators and the peers ask comes through it
services: [encoder, memory, scorer, uplink]
cameras:
  - {name: front, source: "0"}
memories:
  - name: main
    cameras: ["*"]
    file: /var/lib/ivm/main.npz
    save_every: 5
scorer:
  results_dir: /var/lib/ivm/results
settings:
  input_size: 320
