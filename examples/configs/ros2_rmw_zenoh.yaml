# Nav2 robots on ROS 2 Jazzy with rmw_zenoh, read and commanded without a ROS install.
#   uv run python examples/robots/ros2_robot.py --listen tcp/127.0.0.1:7447 --count 2   # stand-in robots
#   uv run fleetmesh run examples/configs/ros2_rmw_zenoh.yaml
#   uv run fleetmesh send amr/robot1 move_to x=3 y=2
gateway:
  id: ros2-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7448]
connectors:
  - type: ros2
    name: nav2
    fleet: amr
    zenoh:                          # the robots' Zenoh router (rmw_zenohd), not the fleet bus
      mode: client
      connect: [tcp/127.0.0.1:7447]
      listen: []
    distro: jazzy                   # type store and RIHS01 type hashes (humble: no hashes)
    domain_id: 0                    # ROS_DOMAIN_ID
    profile: nav2                   # pose, velocity, battery, errors, map, move_to, velocity, cancel
    robots:
      - {id: robot1, namespace: /robot1}
      - {id: robot2, namespace: /robot2}
