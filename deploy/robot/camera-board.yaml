# !!! WARNING: PLAIN.  Connects to a main board that accepts anyone (deploy/robot/main-board.yaml: no TLS,
# !!! no authentication, no access control).  On a network you do not fully trust use
# !!! deploy/secure/robot/camera-board.yaml instead.
# (b) A robot, camera board: the encoder for the cameras plugged into this board.
#   ivm up -c deploy/robot/camera-board.yaml       (or deploy/systemd/ivm-encoder.service)
# Set MAIN_BOARD's address below (or IVM_CONNECT=tcp/10.0.0.1:7447 in the environment).
robot: rover1
router: null
hub: null
zenoh:
  mode: client
  connect: [tcp/main-board.local:7447]
  listen: []
services: [encoder]
cameras:
  - {name: front, source: "0"}                          # V4L2 camera index 0
  - {name: rear, source: "rtsp://127.0.0.1:8554/rear"}   # an RTSP camera on this board
  # - {name: arm, source: "zenoh/ivm/rover1/camera/arm/image"}   # images published on Zenoh
settings:
  input_size: 320                  # must match the main board's
