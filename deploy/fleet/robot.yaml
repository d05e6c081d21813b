# !!! WARNING: PLAIN.  No TLS, no authentication, no access control (see deploy/fleet/secure/ for the secure fleet).
# A fleet robot's main board: its own router, joined to the base station's router (Zenoh's router-to-router
# routing), the encoder, memory and scorer as in deploy/robot/, and the uplink, which sends the base only the
# interesting events under a budget and keeps them on disk while the link is down.
#   ivm up -c deploy/fleet/robot.yaml --robot rover2      (each robot its own name)
# Camera boards, if any, connect to this board's router as in deploy/robot/camera-board.yaml.
robot: rover1
router: [tcp/0.0.0.0:7447]         # this robot's boards connect here
hub: null
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]    # the services are clients of this board's router
  listen: []
  lease_ms: 3000                   # a radio link that drops is noticed within 3 s
  reconnect_ms: 500                # and the base reached again within 0.5 s of it coming back
fleet:
  base: base
  connect: [tcp/base.local:7447]   # the base station's router (its address on the robots' radio network)
  uplink_kbps: 256                 # the events' share of the radio link
  horizon_s: 60                    # a backlog sent within a minute goes in time order, a larger one by score
  queue_dir: /var/lib/ivm/uplink   # events waiting for the base (survive restarts)
  queue_events: 1000
  queue_mb: 64
  jpeg_bytes: 24000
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
