# !!! WARNING: PLAIN AND OPEN.  This router listens on EVERY interface (tcp/0.0.0.0:7447) with NO TLS,
# !!! NO AUTHENTICATION and NO ACCESS CONTROL: anything that reaches the robot's network can reset,
# !!! restore or copy out the memory and change its rates.  Use it only on a closed network you trust;
# !!! otherwise run deploy/secure/robot/main-board.yaml (mutual TLS, identities, access control).
# (b) A robot, main board: the router, the memory and the scorer.
#   ivm up -c deploy/robot/main-board.yaml        (or the systemd units in deploy/systemd)
# Camera boards connect to this board's router on port 7447.  The memory and the scorer are
# clients of the router on loopback, so features cross the robot's network once.
robot: rover1
router: [tcp/0.0.0.0:7447]         # every interface, NO authentication (see the warning above)
hub: null
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]
  listen: []
services: [memory, scorer]
memories:
  - name: main
    cameras: ["*"]                 # or one memory per camera: [{name: front, cameras: [front]}, ...]
    file: /var/lib/ivm/main.npz    # loaded at start, saved every few seconds and on SIGTERM
    save_every: 5
scorer:
  results_dir: /var/lib/ivm/results
settings:
  memory_size: 1000
  input_size: 320
  window: 100
  top_k: 5
