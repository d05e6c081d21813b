# (d) A ROS 2 robot on rmw_zenoh: its router (rmw_zenohd) is already running on tcp/[::]:7447.
#   ros2 run rmw_zenoh_cpp rmw_zenohd          # started by the robot's bring-up, not by ivm
#   ivm up -c deploy/ros2/robot.yaml           # or: ros2 launch deploy/ros2/ivm.launch.py
# Every ivm service is a Zenoh *client* of that router: nothing of ivm listens, 7447 stays rmw_zenohd's.
# The camera comes from a ROS 2 topic (sensor_msgs/msg/Image or CompressedImage), the domain from
# ROS_DOMAIN_ID; scores, events and heat maps go back as ROS 2 topics under /ivm (see services/ros2/README.md).
robot: rover1
router: null                       # rmw_zenohd routes
hub: null
zenoh:
  mode: client
  connect: [tcp/127.0.0.1:7447]    # rmw_zenohd on this machine
  listen: []
  # config_file: /etc/ivm/zenoh-client.json5   # a Zenoh JSON5 file, used as written (TLS, auth, ...)
services: [encoder, memory, scorer, ros2]
cameras:
  - {name: front, source: "ros2:/camera/image_raw"}
  # - {name: rear, source: "ros2:/rear/image_raw/compressed"}    # CompressedImage (jpeg, png) works too
memories:
  - name: main
    cameras: ["*"]
    file: /var/lib/ivm/main.npz
scorer:
  results_dir: /var/lib/ivm/results
ros2:
  namespace: /ivm                  # /ivm/<camera>/score, /ivm/<camera>/event, /ivm/<camera>/heatmap/compressed
  node: ivm
  heatmap: true
  # domain_id: 0                   # default: ROS_DOMAIN_ID, else 0
  distro: jazzy                    # jazzy, kilted, rolling; humble: no type hashes, 24-byte GIDs
settings:
  input_size: 320
