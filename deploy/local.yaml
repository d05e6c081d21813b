# (a) One machine, the embedded default: what `ivm up` uses with no config.
# Every service is a Zenoh peer listening on loopback only (ephemeral port) and connecting to
# the hub, which is `ivm up`'s own session; peers then meet directly (gossip over the
# connection, multicast scouting off).  Nothing listens on another interface.
robot: robot
prefix: ivm
hub: [tcp/127.0.0.1:7447]          # ivm up listens here
router: null                       # no separate router process
zenoh:
  mode: peer
  connect: [tcp/127.0.0.1:7447]
  listen: [tcp/127.0.0.1:0]
  multicast_scouting: false
services: [encoder, memory, scorer]
cameras: []                        # none: ivm up plays the bundled bikes.mp4 as camera "bikes"
memories:
  - name: main
    cameras: ["*"]                 # one memory shared by every camera
    file: null                     # e.g. state/main.npz to keep it across restarts
    save_every: 5
scorer:
  results_dir: null                # e.g. out/results: <camera>.txt in the SubT format
settings: {}                       # any ivm setting (read_rate, memory_size, input_size, ...)
