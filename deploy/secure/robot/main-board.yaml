# (b') A robot, secure: the main board runs the router, the memory and the scorer.
#   ivm certs /etc/ivm/certs --board front-board --board arm-board --host main-board.local --host 10.0.0.1
#   (on a workstation; the CA keys stay in /etc/ivm/certs-ca/ there; copy to each board ca.pem and that board's
#   own folder NAME/ only)
#   IVM_CERTS=/etc/ivm/certs ivm up -c deploy/secure/robot/main-board.yaml
# The router listens on every interface, but only for TLS with a client certificate of this robot's CA,
# and its access control (shared/security.py) decides per identity what may pass:
#   front-board, arm-board: publish only their cameras' features, status and images (and liveliness);
#   memory, scorer: only what they serve; viewer: state/top/window, scores, events, status;
#   operator: also reset, restore, rates, snapshot and the other memory operations.
# The memory and the scorer are TLS clients of the router on loopback, as every other process.
robot: rover1
router: [tls/0.0.0.0:7447]         # every interface, TLS with client certificates only
hub: null
zenoh:
  mode: client
  connect: [tls/127.0.0.1:7447]
  listen: []
  lease_ms: 3000                   # a board whose link drops is noticed within 3 s (Zenoh default 10 s)
  reconnect_ms: 500                # and reconnected within 0.5 s of the link or router coming back
security:
  certs: null                      # $IVM_CERTS, e.g. /etc/ivm/certs
  identities: {memory: memory, scorer: scorer, up: viewer, client: viewer}
  boards:                          # camera-board identity -> its cameras (names unique across boards)
    front-board: [front, rear]
    arm-board: [arm]
  operators: [operator]
  viewers: [viewer]
services: [memory, scorer]
memories:
  - name: main
    cameras: ["*"]
    file: /var/lib/ivm/main.npz
    save_every: 5
scorer:
  results_dir: /var/lib/ivm/results
settings:
  memory_size: 1000
  input_size: 320
  window: 100
  top_k: 5
