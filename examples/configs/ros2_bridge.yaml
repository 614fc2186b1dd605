# Nav2 robots on DDS, reached through zenoh-bridge-ros2dds (one bridge per robot, each with its own
# namespace option), plus a custom topic and service.
#   uv run python examples/robots/ros2_robot.py --listen tcp/127.0.0.1:7447 --transport bridge --count 2
#   uv run fleetmesh run examples/configs/ros2_bridge.yaml
gateway:
  id: ros2-bridge-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7448]
connectors:
  - type: ros2
    name: nav2-dds
    fleet: amr
    zenoh: {mode: client, connect: [tcp/127.0.0.1:7447], listen: []}
    distro: humble
    transport: bridge               # keys are <bridge prefix>/<ROS name>; presence from message age
    stale_after: 3
    profile: nav2
    nav2: {pose_topic: amcl_pose, frame_id: map}
    messages:                       # interfaces beyond the Humble store: .msg, .srv or .action text
      std_srvs/srv/Trigger: |
        ---
        bool success
        string message
    commands:
      dock: {service: dock, type: std_srvs/srv/Trigger, success: success, message: message}
    robots:
      - id: robot1
        namespace: /robot1
      - id: robot2
        namespace: /robot2
        topics:                     # any topic to telemetry, beside the profile's
          - topic: odom
            type: nav_msgs/msg/Odometry
            state:
              velocity.linear: twist.twist.linear.x
            telemetry:
              odometry:
                speed: {path: twist.twist.linear.x, symbol: m/s}
                x: {path: pose.pose.position.x, symbol: m}
