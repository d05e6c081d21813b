# (b) A robot, main board: the router, the memory and the scorer.
#   ivm up -c deploy/robot/main-board.yaml        (or the systemd units in deploy/systemd)
# Camera boards connect to this board's router on port 7447.  The memory and the scorer are
# clients of the router on loopback, so features cross the robot's network once.
robot: rover1
router: [tcp/0.0.0.0:7447]         # every interface of the main board; see deploy/README.md for TLS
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
