# (b') A robot, secure: a camera board runs the encoder for its cameras, a TLS client of the main board.
#   IVM_CERTS=/etc/ivm/certs ivm up -c deploy/secure/robot/camera-board.yaml
# /etc/ivm/certs holds ca.pem and this board's folder front-board/ (front-board.pem, front-board.key; 0700/0600),
# nothing more.
# The router lets front-board publish only the cameras main-board.yaml lists for it (front, rear).
# The router's certificate must name the address used below (`ivm certs ... --host main-board.local`).
robot: rover1
router: null
hub: null
zenoh:
  mode: client
  connect: [tls/main-board.local:7447]   # or IVM_CONNECT=tls/10.0.0.1:7447
  listen: []
  lease_ms: 3000                   # a board whose link drops is noticed within 3 s (Zenoh default 10 s)
  reconnect_ms: 500                # and reconnected within 0.5 s of the link or router coming back
  shared_memory: false             # a camera board is another host: its features cross the link
security:
  certs: null                      # $IVM_CERTS
  identities: {encoder: front-board, up: front-board}
services: [encoder]
cameras:
  - {name: front, source: "0"}
  - {name: rear, source: "rtsp://127.0.0.1:8554/rear"}
settings:
  input_size: 320
