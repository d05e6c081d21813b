# (a') One machine, secure: mutual TLS and access control on loopback.
#   ivm certs certs/                                   # once: a CA (its keys in certs-ca/), certs/NAME/ per identity
#   IVM_CERTS=certs/ ivm up -c deploy/secure/local.yaml
#   ivm web-user certs/https/users.json olga --identity operator   # then: ... ivm up -c ... --web (HTTPS, login)
#   IVM_CERTS=certs/ ivm memory state -c deploy/secure/local.yaml --identity viewer
#   IVM_CERTS=certs/ ivm memory reset -c deploy/secure/local.yaml --identity operator
# ivm up starts a router that listens only on tls/127.0.0.1:7447 and accepts only clients holding a
# certificate of the CA in $IVM_CERTS; the encoder, memory, scorer, ivm up itself and the command-line
# clients are TLS clients of it (no process listens on anything else), each under its identity.  The
# router's access control (shared/security.py) lets each identity send and receive only its own keys:
# viewer reads state/top/window, scores, events; only operator may reset, restore, change rates or snapshot.
robot: robot
prefix: ivm
hub: null                          # no plain-TCP hub: the TLS router below is the only way in
router: [tls/127.0.0.1:7447]       # loopback only
zenoh:
  mode: client
  connect: [tls/127.0.0.1:7447]
  listen: []
  multicast_scouting: false
security:
  certs: null                      # the folder of `ivm certs`: $IVM_CERTS
  identities:                      # which certificate each process uses (these are the defaults)
    router: router
    memory: memory
    scorer: scorer
    encoder: encoder
    up: viewer                     # ivm up's own session: it watches liveliness, status and scores
    client: viewer                 # ivm memory/watch without --identity
  boards:                          # camera-board identity -> the cameras it may publish
    encoder: ["*"]                 # one machine: its encoder publishes any camera
  operators: [operator]
  viewers: [viewer]
  passwords: false                 # true: also user/password (`ivm certs DIR --passwords`)
services: [encoder, memory, scorer]
cameras: []                        # none: ivm up plays the bundled bikes.mp4 as camera "bikes"
memories:
  - name: main
    cameras: ["*"]
    file: null
    save_every: 5
settings: {}
