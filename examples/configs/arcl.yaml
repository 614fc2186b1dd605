# An ARCL robot over TCP (the gateway dials it). Start the simulated robot, then the gateway:
#   python examples/robots/arcl_robot.py --port 7171 --password secret
#   ARCL_PASSWORD=secret uv run fleetmesh run examples/configs/arcl.yaml
#   uv run fleetmesh send arcl/ld-1 move_to_goal goal=goal_2
gateway:
  id: arcl-gateway
  command_timeout: 180      # a goto may take minutes; each command's own timeout below decides first
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: tcp
    name: arcl
    fleet: arcl
    vendor: Omron
    model: LD
    offline_after: 2
    backoff: {initial: 0.5, maximum: 15}
    robots:
      - {id: ld-1, host: 127.0.0.1, port: "${ARCL_PORT:-7171}"}
    framing: {terminator: "\r\n", max_length: 4096}
    session:
      timeout: 5
      login:
        - expect: "Enter password:"
        - send: "${ARCL_PASSWORD}"        # from the environment; held as a secret, never logged
        - expect: "^End of commands"
      fail: ["^Invalid password"]
      keepalive: {send: echo, period: 30, idle_timeout: 10}
    poll:
      - send: status
        period: 1
        until: "^Temperature:"
        timeout: 3
    patterns:
      - match: '^Status: (?P<status>Going to|Arrived at|Docking|Docked|Stopping|Stopped|EStop pressed|EStop relieved|Failed going to goal|Idle)'
        state:
          operational_state:
            path: status
            map: {Going to: moving, Arrived at: idle, Docking: docking, Docked: charging, Stopping: moving,
                  Stopped: idle, EStop pressed: emergency_stop, EStop relieved: idle, Failed going to goal: idle,
                  Idle: idle}
          battery.charging: {path: status, map: {Docked: true}, default: false}
      - match: '^Status: (?P<text>.*)$'
        state:
          extra.status: text
      - match: '^StateOfCharge: (?P<soc>\d+(?:\.\d+)?)'
        state:
          battery.percent: {path: soc, unit: percent}
      - match: '^Location: (?P<x>-?\d+(?:\.\d+)?) (?P<y>-?\d+(?:\.\d+)?) (?P<th>-?\d+(?:\.\d+)?)'
        state:
          pose.x: {path: x, unit: mm}
          pose.y: {path: y, unit: mm}
          pose.theta: {path: th, unit: deg}
      - match: '^LocalizationScore: (?P<score>[\d.]+)'
        state:
          extra.localization_score: {path: score, type: float}
      - match: '^Temperature: (?P<t>-?\d+(?:\.\d+)?)'
        telemetry:
          health:
            temperature: {path: t, type: float, symbol: degC}
      # unsolicited lines
      - match: '^EStop pressed'
        state: {operational_state: {const: emergency_stop}}
      - match: '^EStop relieved'
        state: {operational_state: {const: idle}}
      - match: '^Going to '
        state: {operational_state: {const: moving}}
      - match: '^Arrived at '
        state: {operational_state: {const: idle}}
      - match: '^Docked$'
        state: {operational_state: {const: charging}, battery.charging: {const: true}}
    command_errors: ['^CommandError:']
    commands:
      move_to_goal:
        send: "goto ${goal}"
        accepted: "^Going to ${goal}$"
        succeeded: "^Arrived at ${goal}$"
        failed: "^Failed going to goal"
        timeout: 120
      move_to:
        send: "gotoPoint ${pose.x|mm|int} ${pose.y|mm|int} ${pose.theta|deg|int}"
        accepted: "^Going to point"
        succeeded: "^Arrived at point ${pose.x|mm|int} ${pose.y|mm|int} ${pose.theta|deg|int}$"
        failed: "^Failed going to goal"
        timeout: 120
      cancel: {send: stop, succeeded: "^Stopped"}
      dock:
        send: dock
        accepted: "^Docking"
        succeeded: ["^Docked$", "^Arrived at dock$"]
        failed: "^Failed going to goal"
        timeout: 180
