# A gateway for a fleet of MiR-style robots over their REST API.
#
#   MIR_PASSWORD=secret python examples/robots/rest_robot.py --port 8081 --robots 3
#   MIR_PASSWORD=secret uv run fleetmesh run examples/configs/mir.yaml
#   uv run fleetmesh watch --once
#   uv run fleetmesh send mir/mir-1 move_to_goal goal=B
gateway:
  id: mir-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: rest
    name: mir
    fleet: mir
    vendor: MiR
    model: MiR250
    # one simulator process, one path per robot; ${n} is each robot's number
    base_url: "http://127.0.0.1:${MIR_PORT:-8081}/robots/${n}"
    robots: {count: 3, id: "mir-${n}"}
    # or a list, each robot with its own address:
    # robots:
    #   - {id: mir-1, base_url: "http://10.0.0.21"}
    #   - {id: mir-2, base_url: "http://10.0.0.22"}
    # or one port per robot (rest_robot.py --base-port 9001 --robots 2):
    # base_url: "http://127.0.0.1:${port}"
    # robots: [{id: mir-1, vars: {port: 9001}}, {id: mir-2, vars: {port: 9002}}]
    auth: {type: basic, username: admin, password: "${MIR_PASSWORD}"}
    headers: {Accept-Language: en_US}
    timeouts: {connect: 1.0, read: 2.0}
    offline_after: 3
    backoff: {initial: 0.5, maximum: 10}
    endpoints:
      - name: status
        path: /api/v2.0.0/status
        period: 0.5
        state:
          pose.x: position.x
          pose.y: position.y
          pose.theta: {path: position.orientation, unit: deg}
          velocity.linear: {path: velocity.linear, default: 0.0}
          velocity.angular: {path: velocity.angular, unit: deg, default: 0.0}
          battery.percent: battery_percentage
          battery.charging: {path: state_id, map: {8: true}, default: false}
          operational_state:
            path: state_id
            map: {3: idle, 4: paused, 5: moving, 8: charging, 9: docking, 10: emergency_stop,
                  11: manual, 12: error}
            default: unknown
          errors:
            path: errors
            default: []
            each:
              code: {path: code, type: str}
              message: {path: description, default: ""}
              severity: {path: module, map: {Battery: warning, Info: info}, default: fatal}
          task_id: {path: mission_queue_id, type: str, optional: true}
          extra.state_text: {path: state_text, optional: true}
          extra.mission_text: {path: mission_text, optional: true}
        telemetry:
          battery:
            percent: {path: battery_percentage, unit: percent}
            time_remaining: {path: battery_time_remaining, unit: s}
    # the robots' own maps (rest_robot.py --map-robots 2): fetched when the status names another map,
    # and every 2 s while it grows; published as mir/<robot>/map, in the robot's own frame
    map:
      path: /api/v2.0.0/maps/${map_id}
      id: {path: map_id, optional: true}   # in the first endpoint's answers; robots that serve no map say none
      period: 2.0
      fields:
        data: map                          # base64 PNG, read as map_server reads it
        resolution: resolution
        origin.x: origin_x
        origin.y: origin_y
        origin.theta: {path: origin_theta, unit: deg}
      image: {negate: false, occupied_thresh: 0.65, free_thresh: 0.196}
      max_pixels: 16000000
    commands:
      pause: {method: PUT, path: /api/v2.0.0/status, body: {state_id: 4}}
      resume: {method: PUT, path: /api/v2.0.0/status, body: {state_id: 3}}
      # goal: a mission guid (the simulator also takes its mission names: A, B, C, charger)
      move_to_goal:
        method: POST
        path: /api/v2.0.0/mission_queue
        body: {mission_id: "${goal}"}
        success: [201]
        outcome: accepted
        message: {path: id, type: str}
      move_to:
        method: POST
        path: /api/v2.0.0/mission_queue
        body:
          mission_id: move          # the simulator's move mission; a real MiR wants its guid here
          parameters:
            - {id: x, value: "${pose.x}"}
            - {id: y, value: "${pose.y}"}
            - {id: orientation, value: "${pose.theta|deg}"}
        success: [201]
        outcome: accepted
      dock:
        method: POST
        path: /api/v2.0.0/mission_queue
        body: {mission_id: charger}
        success: [201]
        outcome: accepted
      cancel: {method: DELETE, path: /api/v2.0.0/mission_queue, success: [200, 204]}
